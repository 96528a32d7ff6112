"""The benchmarks' programs on a CPU: group programs, learner rows, flop counts, the profilers,
the kernel count and the CPU peer (tiny sizes; numbers are not checked).

Split from tests/test_bench.py so the quick-mode run and these compiles run on different test workers.
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import bench
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import hyper_for
from foda_jax.runner.spec import stack_hypers


def test_group_programs_match_separate_learners():
    """Two agents in one group program compute what each one's own vmapped learn steps compute."""
    sz = bench.QUICK
    agents = [build(bench.learner_config(m, sz.hiddens[0], sz, sz.seed_buffer, "last"), bench.synthetic_spec())
              for m in ("sac", "foda")]
    init, run = bench.group_programs(agents, 3)
    keys = [jax.random.split(jax.random.PRNGKey(g), 2) for g in range(2)]
    hypers = [stack_hypers([hyper_for(a.cfg.method)] * 2) for a in agents]
    states = init(keys, hypers)
    expect = []
    for a, st in zip(agents, states):
        one = jax.vmap(lambda s, a=a: train.learn(a, s, s.env.t, False)[0])
        for _ in range(3):
            st = one(st)
        expect.append(st)
    got, metrics = run(jax.tree_util.tree_map(jnp.copy, states))  # run donates its input
    for e, g in zip(expect, got):
        jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6), e, g)
    assert all(np.all(np.isfinite(m["critic_loss"])) for m in metrics)


def test_one_run_chunk_without_the_run_vmap_matches_the_vmapped_chunk():
    """The scan loop's one-run chunk (no run vmap) computes what the ``run-vmap`` row's chunk does."""
    import jax
    import numpy as np

    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for
    from foda_jax.runner.programs import Programs
    from foda_jax.runner.spec import stack_hypers

    cfg = Config(env="pendulum", method="sac", num_envs=4, hidden=(16, 16), batch_size=16,
                 buffer_size=256, fast_size=64, warmup_steps=16)
    ag = build(cfg)
    progs = Programs(ag, 8, eval_episodes=1)
    init = lambda: progs.init(jax.random.PRNGKey(3)[None], stack_hypers([hyper_for("sac")]))  # noqa: E731
    a, ma = progs.chunk(init())
    b, mb = bench.vmapped_chunk(ag, 8)(init())
    la, lb = jax.tree_util.tree_leaves((a, ma)), jax.tree_util.tree_leaves((b, mb))
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        assert x.shape == y.shape
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-4, atol=1e-4)


def test_flop_count_is_per_update_whatever_the_scan_length_and_seed_count():
    """One learn step's flops: a hand count of its matmuls bounds it; two vmapped seeds count twice one."""
    import dataclasses

    import jax

    from foda_jax.agent import build

    sz = dataclasses.replace(bench.QUICK, buffer=1024, seed_buffer=1024)
    cfg = bench.learner_config("sac", (32, 32), sz, sz.buffer, "")
    ag = build(cfg, bench.synthetic_spec())
    init, _ = bench.learner_programs(ag, 3, None)
    one = bench.program_flops(bench.one_update_program(ag, None), init(jax.random.PRNGKey(0)))
    init2, _ = bench.learner_programs(ag, 3, 2)
    two = bench.program_flops(bench.one_update_program(ag, 2), init2(jax.random.split(jax.random.PRNGKey(0), 2)))
    assert two == pytest.approx(2 * one, rel=0.02)
    # matmul flops alone (2 per multiply-add), forward units of a SAC update: target actor 1 + target
    # twin Q 2 + critic fwd+bwd 2x3 + actor fwd+bwd 3 + twin Q in the actor loss fwd+bwd(input) ~2x2
    o, a, h, b = bench.SYNTH_OBS, bench.SYNTH_ACT, 32, cfg.batch_size
    q = 2 * b * ((o + a) * h + h * h + h)
    pi = 2 * b * (o * h + h * h + h * 2 * a)
    lower = 2 * q + 3 * pi + 6 * q + 4 * q
    assert lower < one < 2 * lower, (one, lower)


def test_profile_chunk_writes_its_report(tmp_path):
    """experiments.diagnostics.profile_chunk on a tiny pendulum row: the trace is read back and summarised."""
    from experiments.diagnostics import profile_chunk

    out = str(tmp_path / "prof")
    assert profile_chunk.main(["--env", "pendulum", "--num-envs", "4", "--quick", "--calls", "1", "--out", out]) == 0
    with open(os.path.join(out, "profile.json")) as f:
        rep = json.load(f)
    assert rep["row"] == "pendulum n=4 ups=1" and rep["iters"] > 0 and rep["top"]
    assert all(r["count"] > 0 and r["total_ms"] >= 0 and not r["name"].startswith("$") for r in rep["top"])
    assert os.path.exists(os.path.join(out, "profile.md"))
    assert profile_chunk.main(["--env", "nope", "--quick", "--out", out]) == 2


def test_profile_learner_mode_counts_per_update_and_sums_kinds(tmp_path):
    """--learner-runs: the learner alone over 2 vmapped runs (metrics of the last update);
    the report's units are run-updates, and its kind rows add up to the busiest thread's time."""
    from experiments.diagnostics import profile_chunk

    out = str(tmp_path / "learner")
    assert profile_chunk.main(["--learner-runs", "2", "--method", "sac", "--variant", "last", "--updates", "3",
                               "--quick", "--calls", "1", "--out", out]) == 0
    rep = json.load(open(os.path.join(out, "profile.json")))
    assert rep["row"] == "learner sac 16x16 x2 seeds last, 3 updates per call"
    assert rep["unit"] == "run-updates" and rep["work_per_call"] == 6 and rep["iters"] == 3
    kinds = rep["kinds"]["rows"]
    assert kinds and sum(r["share"] for r in kinds) == pytest.approx(1.0)
    assert "run-updates/s" in open(os.path.join(out, "profile.md")).read()
    assert rep["kinds"]["kernels"] and rep["kinds"]["us_per_iter"] > 0
    os.remove(os.path.join(out, "profile.md"))  # --resummarise: the report again, from the trace
    assert profile_chunk.main(["--resummarise", out]) == 0
    again = json.load(open(os.path.join(out, "profile.json")))
    assert again["kinds"] == rep["kinds"] and os.path.exists(os.path.join(out, "profile.md"))
    assert profile_chunk.main(["--resummarise", str(tmp_path / "none")]) == 2
    assert profile_chunk.main(["--learner-runs", "2", "--quick"]) == 2  # no --out
    assert profile_chunk.main(["--learner-runs", "2", "--updates", "1", "--quick", "--out", out]) == 2


def test_learner_rows_last_variant_trains_as_the_mean_one():
    """bench.learner_programs with train_metrics "last": the same new state as "mean" to float
    rounding, and the last update's metrics (the mean's differ from them)."""
    sz = bench.QUICK
    runs = []
    for variant in ("", "last"):
        agent = build(bench.learner_config("sac", (16, 16), sz, 1024, variant), bench.synthetic_spec(),
                      layout=bench.variant_layout(variant))
        init, run = bench.learner_programs(agent, 3, 2, jit_init=True)
        runs.append(run(init(jax.random.split(jax.random.PRNGKey(0), 2))))
    (a, ma), (b, mb) = runs
    for x, y in zip(jax.tree_util.tree_leaves(a.actor.params), jax.tree_util.tree_leaves(b.actor.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
    assert ma["critic_loss"].shape == mb["critic_loss"].shape == (2,)
    assert not np.allclose(np.asarray(ma["critic_loss"]), np.asarray(mb["critic_loss"]))


def test_profile_compare_mode_profiles_the_programs_learning_chunk(tmp_path):
    """--compare: the program foda-compare builds (union learner, 2 runs), past warm-up."""
    from experiments.diagnostics import profile_chunk

    out = str(tmp_path / "cmp")
    flags = ("--tasks=pendulum --method=sac,foda --num-seeds=1 --num-envs=2 --preset=cpu --hidden=8,8 "
             "--batch-size=8 --buffer-size=256 --fast-size=32 --warmup=8 --steps=100")
    assert profile_chunk.main(["--compare=" + flags, "--iters", "2", "--calls", "1", "--out", out]) == 0
    rep = json.load(open(os.path.join(out, "profile.json")))
    assert rep["row"] == "pendulum sac/foda x1 seeds (2 runs), n=2 per run"
    assert rep["work_per_call"] == 2 * 2 * 2 and rep["unit"] == "env steps"
    assert profile_chunk.main(["--compare=--tasks=pendulum,cartpole-balance", "--out", out]) == 2


def test_kernel_count_prices_the_bookkeeping(tmp_path):
    """experiments.diagnostics.kernel_count: dropping the metrics, then the nonfinite bits, never adds kernels;
    the hand-made HLO line counts as one fusion; --peer adds Brax's SAC update as a row."""
    from experiments.diagnostics import kernel_count

    assert kernel_count.count_ops("  %f = f32[] fusion(%a), kind=kLoop\n  %d = f32[2] dot(%x, %y)") == dict(
        fusion=1, dot=1, reduce=0, **{"custom-call": 0})
    per = kernel_count.count_method("sac", (16, 16), batch=8)
    assert per["full"]["fusion"] > per["state"]["fusion"] >= per["bare"]["fusion"] > 0
    assert 0 < per["flat"]["fusion"] < per["full"]["fusion"]  # one Adam per network, not per leaf
    out = str(tmp_path / "k")
    assert kernel_count.main(["--methods", "sac", "--hidden", "8", "--peer", "--out", out]) == 0
    with open(os.path.join(out, "kernels.json")) as f:
        counts = json.load(f)["counts"]
    assert set(counts["sac"]) == set(kernel_count.VARIANTS)
    assert counts["brax sac"]["peer"]["dot"] > 0 and counts["brax sac"]["peer"]["fusion"] > 0
    assert kernel_count.main(["--methods", "nope"]) == 2


def test_loop_body_ops_counts_one_trip_of_the_update_loop():
    """kernel_count.loop_body_ops picks the while loop whose body holds the most dots and counts
    the instructions that run in it (parameters, tuples, constants and bitcasts are free)."""
    from experiments.diagnostics import kernel_count

    def f(x, w):
        small = jax.lax.scan(lambda c, _: (c + 1.0, None), x, None, length=3)[0]  # a loop with no dot
        return jax.lax.scan(lambda c, _: (jnp.tanh(c @ w) @ w, None), small, None, length=5)[0]
    x = jnp.ones((8, 8))
    text = jax.jit(f).lower(x, x).compile().as_text()
    ops = kernel_count.loop_body_ops(text)
    assert 2 <= ops["dot"] + ops["fusion"] and ops["ops"] >= ops["dot"] + ops["fusion"] + ops["copy"]
    hand = """HloModule m

%body (p: (s32[], f32[2])) -> (s32[], f32[2]) {
  %p = (s32[], f32[2]) parameter(0)
  %g = f32[2]{0} get-tuple-element(%p), index=1
  %d = f32[2]{0} dot(%g, %g)
  %c = f32[2]{0} copy(%d)
  ROOT %t = (s32[], f32[2]) tuple(%i, %c)
}

ENTRY %main (a: f32[2]) -> f32[2] {
  %w = (s32[], f32[2]) while(%init), condition=%cond, body=%body
}
"""
    assert kernel_count.loop_body_ops(hand) == dict(ops=2, fusion=0, dot=1, copy=1, fusion_bytes=0)
    fused = hand.replace("  %c = f32[2]{0} copy(%d)\n",
                         "  %c = f32[2]{0} copy(%d)\n  %f = (f32[2,3]{1,0}, pred[4]) fusion(%c), kind=kLoop\n")
    assert kernel_count.loop_body_ops(fused) == dict(ops=2, fusion=0, dot=1, copy=1, fusion_bytes=28)
    assert kernel_count.shape_bytes("(f32[2,3]{1,0}, s32[], bf16[4])") == 24 + 4 + 8
    with pytest.raises(ValueError, match="no while"):
        kernel_count.loop_body_ops("ENTRY %main () -> f32[] {\n  %c = f32[] constant(0)\n}\n")


def test_steady_e2e_row_times_the_learning_only_chunk():
    """An e2e ``steady`` row: one warm-up-only chunk untimed, then learning in every timed call."""
    p = dict(env="pendulum", num_envs=4, ratio="1", ups=1.0, method="sac", steady=True)
    row = bench.bench_e2e(p, bench.QUICK, 1, bench.SpecCache())
    assert row["status"] == "ok" and row["name"] == "pendulum n=4 ups=1 steady", row
    assert row["settings"]["chunk_phase"] == "learning" and row["learning_in_timed_window"]
    assert row["warmup_chunk_s"] > 0 and row["value"] > 0


def test_cpu_peer_xla_variants_parse_and_compile_the_same_program():
    """experiments.diagnostics.cpu_peer's --xla-options: entries parse to typed options, malformed ones are
    one-line errors, and a program compiled with options computes what the default compile does."""
    import jax
    from experiments.diagnostics.cpu_peer import _CompiledWith, xla_variants
    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for
    from foda_jax.runner.programs import Programs
    from foda_jax.runner.spec import stack_hypers

    assert xla_variants("none; xla_cpu_enable_fast_math=false,xla_cpu_parallel_codegen_split_count=3") == {
        "none": None, "xla_cpu_enable_fast_math=false,xla_cpu_parallel_codegen_split_count=3":
            {"xla_cpu_enable_fast_math": False, "xla_cpu_parallel_codegen_split_count": 3}}
    assert xla_variants("xla_cpu_max_isa=AVX2") == {"xla_cpu_max_isa=AVX2": {"xla_cpu_max_isa": "AVX2"}}
    with pytest.raises(ValueError, match="No such compile option") as e:
        xla_variants("none;not_an_xla_option=x")
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="NAME=VALUE"):
        xla_variants("a")
    with pytest.raises(ValueError, match="no variant"):
        xla_variants(" ; ")
    agent = build(Config(env="pendulum", method="sac", num_envs=2, hidden=(8,), batch_size=4, buffer_size=64,
                         fast_size=16, warmup_steps=0))
    states = []
    for progs in (Programs(agent, 2), _CompiledWith(agent, 2, {"xla_cpu_enable_fast_math": False})):
        s = progs.init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for("sac")]))
        states.append(progs.chunk_of(2, "learning")(s)[0])
    for a, b in zip(jax.tree_util.tree_leaves(states[0]), jax.tree_util.tree_leaves(states[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_cpu_peer_refuses_bad_updates_per_step(capsys):
    """experiments.diagnostics.cpu_peer --updates-per-step takes numbers >= 0: anything else is a usage error
    (exit 2) before any chunk compiles."""
    from experiments.diagnostics import cpu_peer

    for bad in ("1,-1", "one", ""):
        with pytest.raises(SystemExit) as e:
            cpu_peer.main(["--updates-per-step", bad, "--no-peer"])
        assert e.value.code == 2 and "--updates-per-step" in capsys.readouterr().err


def test_cpu_peer_paired_times_one_call_after_each_timed_brax_epoch(monkeypatch, capsys):
    """experiments.diagnostics.cpu_peer --paired: each of our chunks is called once after each of Brax's timed
    epochs (none after the compiling one), and the per-pair ratios are printed; --paired without
    Brax is a usage error."""
    from experiments import bench
    from experiments.diagnostics import cpu_peer

    for name, value in dict(ENV="pendulum", NUM_ENVS=2, BATCH=8, BUFFER=2048, HIDDEN=(8,)).items():
        monkeypatch.setattr(cpu_peer, name, value)
    calls = []
    monkeypatch.setattr(cpu_peer, "time_ours", lambda progs, iters, rounds, rates: (
        calls.append(rounds), [rates[m].append(50.0 * (len(calls) + 1)) for m in progs]))

    def fake_peer(sz, repeats, after_epoch=None):  # rates 100, 200, 300 for the timed epochs
        for _ in range(repeats + 1):
            after_epoch()
        return {"times_s": [sz.peer_steps_per_epoch * sz.peer_envs / (100.0 * k) for k in range(1, repeats + 1)]}
    monkeypatch.setattr(bench, "bench_peer", fake_peer)
    assert cpu_peer.main(["--paired", "--methods", "sac", "--iters", "2", "--peer-epochs", "3",
                          "--peer-steps", "2", "--rounds", "9"]) == 0
    out = capsys.readouterr().out
    assert calls == [1, 1, 1]  # one round after each timed epoch; --rounds ignored
    assert "3 calls" in out and "brax sac" in out
    # pairs (100, 100), (150, 200), (200, 300): ratios 1.0, 0.75, 0.67
    assert "ours sac / brax sac, paired = 0.75 (range 0.67-1.00, 3 pairs; ours faster in 0): 1.000 0.750 0.667" in out
    with pytest.raises(SystemExit) as e:
        cpu_peer.main(["--paired", "--no-peer"])
    assert e.value.code == 2 and "--paired" in capsys.readouterr().err
