"""The trainer's chunks: the named run axis, phases, last-update metrics, planned and precompiled programs.

Split from tests/test_train.py so the two halves run on different test workers.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import tiny
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import hyper_for


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_named_run_axis_chunk_matches_plain_vmap():
    # The programs vmap runs with axis_name=RUN_AXIS so the warm-up test and the
    # env resets are real branches; the result must match the plain vmap.
    from foda_jax.runner.programs import Programs

    cfg = tiny(method="foda", total_steps=200, warmup_steps=100)
    ag = build(cfg)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    hs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 2), hyper_for("foda"))
    progs = Programs(ag, 200, 2)
    named, nm = progs.chunk(progs.init(keys, hs))
    plain, pm = jax.jit(jax.vmap(train.make_chunk(ag, 200)))(progs.init(keys, hs))
    assert int(np.asarray(named.env.episodes).sum()) == 2  # one reset per run (200-step episodes)
    np.testing.assert_array_equal(np.asarray(named.replay.data.obs), np.asarray(plain.replay.data.obs))
    for x, y in zip(_leaves((named.actor.params, nm["critic_loss"])), _leaves((plain.actor.params, pm["critic_loss"]))):
        np.testing.assert_allclose(x, y, rtol=2e-3, atol=2e-4, equal_nan=True)
    assert np.isnan(np.asarray(nm["critic_loss"])[:, :99]).all()  # no learning before warm-up


def test_last_update_metrics_train_the_same_and_report_the_last_update():
    """train_metrics "last": the same new state as "mean" (to float rounding: the programs fuse
    differently), metrics
    equal to the last of the updates' own, and the non-finite bits read from that update."""
    from foda_jax.layout import Layout

    cfg = tiny(method="foda", num_envs=4, updates_per_step=1.0, buffer_size=400, fast_size=40, warmup_steps=0)
    ag_mean, ag_last = build(cfg), build(cfg, layout=Layout(train_metrics="last"))
    st = train.init_state(ag_mean, jax.random.PRNGKey(3), hyper_for("foda"))
    st = jax.jit(lambda s: jax.lax.scan(lambda c, _: (train.update(ag_mean, c)[0], None), s, None, length=20)[0])(st)
    many = lambda ag: jax.jit(lambda s: train.learn_many(ag, s, s.env.t, phase="learning"))  # noqa: E731
    (a, ma), (b, mb) = many(ag_mean)(st), many(ag_last)(st)
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    _, stacked = jax.jit(lambda s: train.learn_steps(ag_mean, s, s.env.t, cfg.updates_per_iter))(st)
    assert set(mb) == set(ma)
    for k in mb:
        np.testing.assert_allclose(np.asarray(mb[k]), np.asarray(stacked[k])[-1], rtol=1e-6, atol=1e-7, err_msg=k)
        np.testing.assert_allclose(np.asarray(ma[k]), np.asarray(stacked[k]).mean(0), rtol=1e-5, atol=1e-6,
                                   err_msg=k)
    assert any(not np.allclose(np.asarray(ma[k]), np.asarray(mb[k])) for k in ma)
    poisoned = st.replace(replay=st.replay.replace(data=st.replay.data.replace(
        reward=st.replay.data.reward.at[:].set(jnp.nan))))
    assert int(many(ag_last)(poisoned)[0].nonfinite) == int(many(ag_mean)(poisoned)[0].nonfinite) != 0


def test_phase_chunks_give_the_same_training_as_the_warmup_test():
    """make_chunk's "warmup"/"learning" phases (no warm-up test compiled) match "any" chunk by chunk."""
    from foda_jax.runner.programs import Programs

    # 25 iterations of 4 envs; warm-up ends at env step 40 (iteration 10): phases warmup, any, learning
    cfg = tiny(method="foda", num_envs=4, total_steps=100, warmup_steps=40, buffer_size=400, fast_size=40)
    ag = build(cfg)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    hs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 2), hyper_for("foda"))
    progs = Programs(ag, 8, 1)
    assert [train.chunk_phase(cfg, it, 8) for it in (0, 8, 16)] == ["warmup", "any", "learning"]
    # iteration 9 (env step 36) is the last warm-up one, iteration 10 the first that learns
    assert train.chunk_phase(cfg, 1, 9) == "warmup" and train.chunk_phase(cfg, 2, 9) == "any"
    assert train.chunk_phase(cfg, 10, 1) == "learning"
    a, b = progs.init(keys, hs), progs.init(keys, hs)  # two copies: chunks donate their input
    for it, n in ((0, 8), (8, 8), (16, 8)):
        a, ma = progs.chunk_of(n)(a)
        b, mb = progs.chunk_of(n, train.chunk_phase(cfg, it, n))(b)
        for x, y in zip(_leaves((a, ma)), _leaves((b, mb))):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, equal_nan=True)
    assert np.isnan(np.asarray(mb["critic_loss"])).sum() == 0
    with pytest.raises(ValueError, match="phase"):
        train.make_chunk(ag, 3, phase="learn")


def test_loop_runs_the_learning_chunk_only_when_warmup_ends_at_a_chunk_boundary():
    """loop.run_phase: warm-up chunks "warmup"; after them "learning" if warm-up ended on a
    chunk boundary, else "any" from the chunk it ends in (one learning program, not two)."""
    from foda_jax.runner.loop import run_phase

    cfg = tiny(num_envs=4, warmup_steps=40, buffer_size=400)  # iteration 10 is the first to learn
    assert [run_phase(cfg, it, 8, 8) for it in (0, 8, 16)] == ["warmup", "any", "any"]
    assert [run_phase(cfg, it, 5, 5) for it in (0, 5, 10, 15)] == ["warmup", "warmup", "learning", "learning"]
    assert run_phase(cfg, 10, 3, 5) == "learning"  # a resumed run's chunk that starts off a boundary
    odd = tiny(num_envs=4, warmup_steps=38, buffer_size=400)  # still iteration 10 (38/4 rounds up)
    assert [run_phase(odd, it, 5, 5) for it in (5, 10)] == ["warmup", "learning"]
    assert run_phase(tiny(warmup_steps=0), 0, 7, 7) == "learning"


def test_chunks_end_on_multiples_and_evaluations_on_crossings():
    """logs.chunk_length cuts chunks on multiples of the chunk (a resume off a boundary first
    finishes its chunk); logs.eval_due fires when (prev, now] holds a multiple of ``every``."""
    from foda_jax.runner.report import logs

    assert [logs.chunk_length(it, 8, 20) for it in (0, 8, 16, 3)] == [8, 8, 4, 5]
    assert logs.iters_total(tiny(total_steps=10, num_envs=4)) == 2 and logs.iters_total(tiny(total_steps=3, num_envs=4)) == 1
    assert logs.eval_due(0, 100, 100) and not logs.eval_due(100, 150, 100) and logs.eval_due(150, 200, 100)
    assert not logs.eval_due(0, 100, 0)


def test_one_env_learning_chunk_copies_no_buffer():
    """At one env the insert stays a scatter: a learning-only chunk's compiled program holds no
    copy of a buffer-sized array (a dynamic-update-slice there was copied 8x per iteration)."""
    import re

    from foda_jax.runner.programs import Programs
    from foda_jax.runner.spec import stack_hypers

    cap = 1237  # a size no other array has
    cfg = tiny(method="sac", num_envs=1, buffer_size=cap, warmup_steps=10)
    progs = Programs(build(cfg), 20, 1)
    st = progs.init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for("sac")]))
    shape = re.compile(r"\[(1,)?%d[,\]]" % cap)
    for phase in ("any", "learning"):
        hlo = progs.chunk_of(20, phase).lower(st).compile().as_text()
        assert any(shape.search(line) for line in hlo.splitlines())  # the pattern finds the buffer
        copies = [line for line in hlo.splitlines() if " copy(" in line and shape.search(line.split("=")[1])]
        assert not copies, (phase, copies[:2])


def test_planned_chunks_are_the_programs_the_loop_runs():
    """loop.planned_chunks: the warm-up and learning programs in order of first use, a resumed
    run's partial first chunk, and no shorter last chunk."""
    from foda_jax.runner.loop import planned_chunks

    cfg = tiny(num_envs=4, warmup_steps=40, buffer_size=400)  # iteration 10 is the first to learn
    assert planned_chunks(cfg, 0, 23, 5) == [(5, "warmup"), (5, "learning")]  # the 3-iteration tail left out
    assert planned_chunks(cfg, 0, 24, 8) == [(8, "warmup"), (8, "any")]
    assert planned_chunks(cfg, 12, 30, 5) == [(3, "learning"), (5, "learning")]  # resumed off a boundary
    assert planned_chunks(cfg, 0, 3, 5) == [(3, "warmup")]  # one short chunk is the first chunk
    assert planned_chunks(cfg, 30, 30, 5) == []


def test_precompiled_programs_train_the_same_and_compile_once(tmp_path):
    """loop.run with precompile against without (the default): identical metrics.csv and final
    state, and no program compiled twice (XLA backend compiles counted by jax.monitoring)."""
    import pandas as pd
    from foda_jax.runner import loop, spec
    from foda_jax.runner.options import RunOptions

    compiles, live = [], [True]  # jax.monitoring has no public unregister: the listener goes quiet after the test
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: compiles.append(name) if live[0] and name.endswith("backend_compile_duration")
        else None)
    cfg = tiny(method="foda", num_envs=2, total_steps=240, warmup_steps=80, buffer_size=400)
    run_spec = spec.run_spec(cfg, spec.labels(["sac", "foda"], [10.0], [5.0], [0]))
    outs, counts = {}, {}
    try:
        for pre in (False, True):
            jax.clear_caches()
            start = len(compiles)
            options = RunOptions(chunk_steps=40, eval_episodes=2, eval_every=120, progress=False, precompile=pre)
            out = loop.run(run_spec, str(tmp_path / str(pre)), options, log=lambda *a: None)
            counts[pre], outs[pre] = len(compiles) - start, out
    finally:
        live[0] = False
    a, b = (pd.read_csv(tmp_path / str(p) / "metrics.csv") for p in (False, True))
    pd.testing.assert_frame_equal(a, b)
    for x, y in zip(_leaves(outs[False]["state"]), _leaves(outs[True]["state"])):
        np.testing.assert_array_equal(x, y)
    assert counts[True] == counts[False] > 0, counts
