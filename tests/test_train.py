"""The trainer: SAC learns pendulum; seeds differ; vmap == separate runs; no retrace."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import tiny
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import hyper_for
from foda_jax.envs import builtin
from foda_jax.envs.base import EnvSpec


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_sac_learns_pendulum():
    """Random policies score about -1200 to -1500; a learned swing-up beats -400."""
    cfg = tiny(method="sac", total_steps=10_000, warmup_steps=1000, hidden=(64, 64), batch_size=128,
               buffer_size=20_000, critic_lr=3e-4)
    ag = build(cfg)
    st, _ = jax.jit(train.make_train(cfg, ag))(jax.random.PRNGKey(0), hyper_for("sac"))
    ret = float(jax.jit(train.make_eval(ag, 10))(st.actor.params, jax.random.PRNGKey(1)))
    assert ret > -400, ret


def test_seeds_differ_and_one_seed_repeats_exactly():
    cfg = tiny(method="foda", total_steps=200)
    run = jax.jit(train.make_train(cfg))
    h = hyper_for("foda")
    a, ma = run(jax.random.PRNGKey(1), h)
    b, mb = run(jax.random.PRNGKey(1), h)
    c, mc = run(jax.random.PRNGKey(2), h)
    for x, y in zip(_leaves((a, ma)), _leaves((b, mb))):
        np.testing.assert_array_equal(x, y)
    pa, pc = _leaves(a.actor.params), _leaves(c.actor.params)
    assert all(not np.allclose(x, y) for x, y in zip(pa, pc))
    assert not np.allclose(np.asarray(ma["critic_loss"]), np.asarray(mc["critic_loss"]))


def test_vmap_over_three_seeds_matches_three_separate_runs():
    cfg = tiny(method="lfiw", total_steps=200)
    run = train.make_train(cfg)
    h = hyper_for("lfiw")
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    hs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), h)
    vst, vm = jax.jit(jax.vmap(run))(keys, hs)
    single = jax.jit(run)
    for i in range(3):
        st, m = single(keys[i], h)
        np.testing.assert_allclose(np.asarray(vm["critic_loss"][i]), np.asarray(m["critic_loss"]),
                                   rtol=2e-3, atol=1e-5)
        for x, y in zip(_leaves(vst.actor.params), _leaves(st.actor.params)):
            np.testing.assert_allclose(x[i], y, rtol=2e-3, atol=2e-4)
        np.testing.assert_array_equal(np.asarray(vst.replay.data.action[i][:100]),
                                      np.asarray(st.replay.data.action[:100]))  # warm-up actions
    # the same with the named run axis (real branches for resets and warm-up)
    named = train.make_train(cfg, run_axis=train.RUN_AXIS)
    nst, nm = jax.jit(jax.vmap(named, axis_name=train.RUN_AXIS))(keys, hs)
    np.testing.assert_array_equal(np.asarray(nst.replay.data.action[:, :100]),
                                  np.asarray(vst.replay.data.action[:, :100]))
    np.testing.assert_allclose(np.asarray(nm["critic_loss"]), np.asarray(vm["critic_loss"]),
                               rtol=2e-3, atol=1e-5, equal_nan=True)


def test_update_is_traced_once():
    base = builtin.pendulum()
    traces = []

    def counting_step(inner, action):
        traces.append(1)
        return base.step(inner, action)

    spec = EnvSpec("pendulum", base.obs_dim, base.act_dim, base.episode_length, base.reset, counting_step)
    cfg = tiny(method="foda", warmup_steps=3)
    ag = build(cfg, env_spec=spec)
    init, update = train.make_update(cfg, ag)
    st = init(jax.random.PRNGKey(0), hyper_for("foda"))
    n0 = len(traces)  # init resets but does not step
    for _ in range(6):  # crosses the warm-up boundary
        st, m = update(st)
    assert len(traces) - n0 == 1 and update._cache_size() == 1
    chunk = jax.jit(train.make_chunk(ag, 5))
    for _ in range(3):
        st, _ = chunk(st)
    assert chunk._cache_size() == 1


def test_steady_rate_leaves_out_compiling_chunks_and_the_first_eval():
    """logs.SteadyRate: a chunk length's first run and the first eval compile, so neither counts."""
    from foda_jax.runner.report.logs import SteadyRate

    r = SteadyRate()
    r.add(10, 100, 60.0)                            # first chunk: compiles, left out
    assert r.rate() is None
    r.add(10, 100, 2.0, 40.0, 0.5, evaluated=True)  # first eval compiles: its 40 s are left out
    r.add(10, 100, 2.0, 1.0, 0.0, evaluated=True)   # a later eval counts as overhead
    r.add(3, 30, 50.0, 1.0, 0.5, evaluated=True)    # a shorter last chunk compiles: its steps and time left out
    assert r.steps == 200
    np.testing.assert_allclose(r.seconds, 2.0 + 0.5 + 2.0 + 1.0 + 1.0 + 0.5)
    assert r.rate() == 200 / 7.0


@pytest.mark.parametrize("poison", ["reward", "obs"])
def test_several_updates_set_the_nonfinite_bits_each_would(poison):
    """learn_many checks the mean of its updates' losses and weights once: the same bits as
    checking every update (:func:`train.learn` with ``check``), here after a NaN enters the buffer."""
    cfg = tiny(method="foda", num_envs=4, updates_per_step=1.0, buffer_size=400, fast_size=40, warmup_steps=0)
    ag = build(cfg)
    st = train.init_state(ag, jax.random.PRNGKey(0), hyper_for("foda"))
    st = jax.jit(lambda s: jax.lax.scan(lambda c, _: (train.update(ag, c)[0], None), s, None, length=30)[0])(st)
    assert int(st.nonfinite) == 0
    field = getattr(st.replay.data, poison)
    st = st.replace(replay=st.replay.replace(data=st.replay.data.replace(**{poison: field.at[:40].set(jnp.nan)})))
    many, _ = jax.jit(lambda s: train.learn_many(ag, s, s.env.t, phase="learning"))(st)
    one_by_one = jax.jit(lambda s: train.learn_steps(ag, s, s.env.t, cfg.updates_per_iter, check=True))(st)[0]
    assert int(many.nonfinite) != 0 and int(many.nonfinite) == int(one_by_one.nonfinite)
    names = [n for i, n in enumerate(train.LOSS_NAMES) if int(many.nonfinite) >> i & 1]
    assert "critic_loss" in names, names
