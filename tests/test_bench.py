"""experiments.bench in --quick mode (CPU, tiny sizes, pendulum): table and JSON, every section.

Numbers are not checked (they depend on the machine); only that every
section produced its rows, timed rows are complete, and nothing retraced.
"""
from __future__ import annotations

import importlib.util
import json
import os

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from experiments import bench
from foda_jax import train
from foda_jax.agent import build


# Quick mode, trimmed to one row per learner program (sac; 2 seeds; 1 env) so the
# test compiles only a few programs (40-55 s cold on a 2-core CPU, ~30 s with the
# persistent cache); the other methods' learners are tested in tests/test_methods.py.
ARGV = ["--quick", "--methods", "sac", "--seed-counts", "2", "--env-counts", "1"]


def test_quick_mode_writes_table_and_json(tmp_path, capsys):
    """Trimmed quick mode in process: every section's rows in bench.json, bench.md and stdout."""
    out = str(tmp_path / "bench")
    code = bench.main(ARGV + ["--out", out])
    printed = capsys.readouterr().out
    assert code == 0

    with open(os.path.join(out, "bench.json")) as f:
        result = json.load(f)
    assert result["meta"]["quick"] is True
    assert result["meta"]["device_kind"] and result["meta"]["jax"]
    rows = result["rows"]
    by_section = {s: [r for r in rows if r["section"] == s] for s in bench.SECTIONS}
    sz = bench.sizes_for(bench.parser().parse_args(ARGV))
    # + the flat-adam and bf16 rows (one width in quick mode)
    assert [r["name"].split()[-1] for r in by_section["updates"]] == ["16x16", "flat-adam", "bf16"]
    assert by_section["updates"][2]["settings"]["matmul_dtype"] == "bfloat16"
    # + bf16 and bf16 flat-adam at the most seeds
    assert len(by_section["seeds"]) == len(sz.seed_methods) * len(sz.seed_counts) + 2
    assert by_section["seeds"][-2]["name"].endswith(" bf16")
    assert by_section["seeds"][-1]["name"].endswith(" bf16 flat-adam")
    assert [r["settings"]["flat_adam"] for r in by_section["seeds"][-2:]] == [False, True]
    assert bench.parser().parse_args(["--seed-variants", "last,bf16 last"]).seed_variants == ("last", "bf16 last")
    assert bench.parser().parse_args(["--seed-variants", ""]).seed_variants == ()
    for r in by_section["updates"] + by_section["seeds"]:  # XLA's flop count and the rate it implies
        assert r["gflop_per_update"] > 0 and r["tflop_per_s"] > 0, r["name"]
    # the comparison's learner as one union program and grouped by auxiliary networks
    assert [r["name"] for r in by_section["groups"]] == [bench.groups_name(1, False), bench.groups_name(1, True)]
    assert by_section["groups"][1]["settings"]["groups"].count(" | ") == 2
    # + a uniform-action row and an adapter-only row per env at the most envs
    assert len(by_section["sim"]) == len(sz.envs) * (len(sz.env_counts) + 2)
    assert sum(r["name"].endswith(" raw") for r in by_section["sim"]) == len(sz.envs)
    uniform = [r for r in by_section["sim"] if r["name"].endswith(" uniform")]
    assert len(uniform) == len(sz.envs) and all(r["status"] == "ok" for r in uniform)
    assert all(r["settings"]["action"] == "uniform [-1,1]" for r in uniform)
    top = max(sz.env_counts)  # at the most envs: plain, uniform, raw
    assert [r["name"] for r in by_section["sim"][:3]] == [bench.sim_name(sz.envs[0], top, v)
                                                        for v in bench.SIM_VARIANTS]
    assert len(by_section["e2e"]) == len(bench.e2e_plan(sz))
    assert [r["status"].split(":")[0] for r in by_section["peer"]] == ["skipped"]
    assert len(by_section["host"]) == len(sz.host_tasks)
    has_metaworld = importlib.util.find_spec("metaworld") is not None
    for r in rows:
        if r["section"] == "peer" or (r["section"] == "host" and not has_metaworld):
            continue
        assert r["status"] == "ok", (r["name"], r["status"])
        assert len(r["times_s"]) == 3 and r["value"] > 0
        assert r["cache_size"] == (None if r["section"] == "host" else 1)  # the host row runs no jitted code
        assert r["settings"]
    assert all(r["learning_in_timed_window"] for r in by_section["e2e"])
    assert {r["settings"]["seeds"] for r in by_section["seeds"]} == set(sz.seed_counts)

    with open(os.path.join(out, "bench.md")) as f:
        table = f.read()
    for r in rows:
        assert f"| {r['section']} | {r['name']} |" in table
        assert f"| {r['section']} | {r['name']} |" in printed
    assert "ours/peer" in table


def test_comparison_groups_split_by_networks():
    """Grouped: sac alone, lfiw with remert (the same discriminator), foda; every group carries its
    methods' learners. Union: one group with all of them, as experiments.compare compiles it."""
    assert bench.comparison_groups(2, grouped=False) == [
        (frozenset({"disc", "value", "remert"}), ["sac", "sac", "lfiw", "lfiw", "remert", "remert", "foda", "foda"])]
    assert bench.comparison_groups(1, grouped=True) == [
        (frozenset(), ["sac"]), (frozenset({"disc", "remert"}), ["lfiw", "remert"]),
        (frozenset({"disc", "value"}), ["foda"])]


def test_group_programs_match_separate_learners():
    """Two agents in one group program compute what each one's own vmapped learn steps compute."""
    sz = bench.QUICK
    agents = [build(bench.learner_config(m, sz.hiddens[0], sz, sz.seed_buffer, "last"), bench.synthetic_spec())
              for m in ("sac", "foda")]
    init, run = bench.group_programs(agents, 3)
    keys = [jax.random.split(jax.random.PRNGKey(g), 2) for g in range(2)]
    hypers = [bench.stack_hypers([bench.hyper_for(a.cfg.method)] * 2) for a in agents]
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


def test_cli_rejects_unknown_section_budget_and_method(capsys):
    """Malformed --sections / --budget / --methods / counts exit 2 before anything runs."""
    with pytest.raises(ValueError, match="unknown section"):
        bench.parse_sections(["updates,nope"])
    assert bench.parse_sections(["updates,seeds", "e2e"]) == ["updates", "seeds", "e2e"]
    with pytest.raises(ValueError, match="bad --budget"):
        bench.parse_budgets(bench.BUDGETS, ["e2e"])
    assert bench.parse_budgets(bench.BUDGETS, ["e2e=5"])["e2e"] == 5.0
    for argv in (["--sections", "nope"], ["--methods", "sac,bogus"], ["--budget", "x=1"],
                 ["--env-counts", "3"], ["--seed-counts", "0"], ["--envs", "cheetah-runn"]):
        with pytest.raises(SystemExit) as e:
            bench.main(["--quick"] + argv)
        assert e.value.code == 2
    assert "unknown method" in capsys.readouterr().err
    only = bench.sizes_for(bench.parser().parse_args(["--envs", "cheetah-run", "--env-counts", "1024"]))
    assert only.envs == ("cheetah-run",) and only.env_counts == (1024,)


def test_e2e_plan_leads_with_peer_row_and_low_ratio_is_one_update_per_iteration():
    """Full-mode e2e rows: peer's row first, 1 or N updates per iteration, warm-up untimed."""
    plan = bench.e2e_plan(bench.FULL)
    first = plan[0]
    assert (first["env"], first["num_envs"], first["ratio"]) == ("humanoid", 16, "1")
    assert not first.get("vmapped") and not first.get("steady")
    # then the same setting without the warm-up test (as the scan loop runs it after warm-up),
    # then through the run vmap
    assert plan[1] == dict(first, steady=True) and bench.e2e_name(plan[1]) == "humanoid n=16 ups=1 steady"
    assert plan[2] == dict(first, vmapped=True) and bench.e2e_name(plan[2]).endswith(" run-vmap")
    assert len(plan) == 2 * (3 + 2) + 2  # 2 envs x (3 ratio-1 rows + 2 low-ratio rows; none at 1 env) + 2 variants
    for p in plan:
        cfg, iters = bench.e2e_config(p, bench.FULL)
        assert cfg.updates_per_iter == (p["num_envs"] if p["ratio"] == "1" else 1)
        if p.get("steady"):  # the first untimed chunk is all warm-up, the timed ones all learn
            assert train.chunk_phase(cfg, 0, iters) == "warmup" and train.chunk_phase(cfg, iters, iters) == "learning"
        else:
            assert cfg.warmup_steps < iters * cfg.num_envs  # warm-up ends inside the first untimed chunk
        assert cfg.buffer_size % cfg.num_envs == 0


def test_e2e_variant_rows_and_the_peer_ratio_reads_only_the_plain_row():
    """--e2e-variant names and configures every e2e row; ours/peer uses the plain float32 row."""
    plan = bench.e2e_plan(bench.FULL, "foda", "bf16 flat-adam")
    assert bench.e2e_name(plan[0]) == "humanoid n=16 ups=1 bf16 flat-adam"
    assert bench.e2e_name(plan[1]) == "humanoid n=16 ups=1 steady bf16 flat-adam"
    for p in plan:
        cfg, _ = bench.e2e_config(p, bench.FULL)
        assert (cfg.matmul_dtype, bench.variant_layout(p["variant"]).flat_adam) == ("bfloat16", True)
    base = dict(env="humanoid", num_envs=16, updates_per_step="1", method="sac")

    def row(value, **settings):
        return dict(section="e2e", status="ok", name=str(settings), value=value, settings={**base, **settings})
    peer = dict(section="peer", status="ok", name="brax-sac", value=1000.0)
    rows = [row(5000.0, matmul_dtype="bfloat16"), row(4000.0, run_vmap=True),
            row(3000.0, chunk_phase="learning"), row(1500.0, flat_adam=True), row(2000.0), peer]
    assert bench.compare_peer(rows, bench.FULL, "sac")["ratio"] == 2.0
    assert bench.compare_peer(rows[:4] + [peer], bench.FULL, "sac")["status"].startswith("not available")
    with pytest.raises(SystemExit) as e:
        bench.parser().parse_args(["--e2e-variant", "fp8"])
    assert e.value.code == 2


def test_one_run_chunk_without_the_run_vmap_matches_the_vmapped_chunk():
    """The scan loop's one-run chunk (no run vmap) computes what the ``run-vmap`` row's chunk does."""
    import jax
    import numpy as np

    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for
    from foda_jax.runner.programs import Programs
    from foda_jax.runner.spec import stack_hypers

    cfg = Config(env="pendulum", method="sac", num_envs=4, hidden=(16, 16), batch_size=16,
                 buffer_size=256, fast_size=64, warmup_steps=16, chunk_steps=32)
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
    """experiments.profile_chunk on a tiny pendulum row: the trace is read back and summarised."""
    from experiments import profile_chunk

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
    from experiments import profile_chunk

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
        agent = build(bench.learner_config("sac", (16, 16), sz, 1024, variant), bench.synthetic_spec())
        init, run = bench.learner_programs(agent, 3, 2, jit_init=True)
        runs.append(run(init(jax.random.split(jax.random.PRNGKey(0), 2))))
    (a, ma), (b, mb) = runs
    for x, y in zip(jax.tree_util.tree_leaves(a.actor.params), jax.tree_util.tree_leaves(b.actor.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)
    assert ma["critic_loss"].shape == mb["critic_loss"].shape == (2,)
    assert not np.allclose(np.asarray(ma["critic_loss"]), np.asarray(mb["critic_loss"]))


def test_profile_compare_mode_profiles_the_programs_learning_chunk(tmp_path):
    """--compare: the program experiments.compare builds (union learner, 2 runs), past warm-up."""
    from experiments import profile_chunk

    out = str(tmp_path / "cmp")
    flags = ("--tasks=pendulum --method=sac,foda --num-seeds=1 --num-envs=2 --preset=cpu --hidden=8,8 "
             "--batch-size=8 --buffer-size=256 --fast-size=32 --warmup=8 --steps=100")
    assert profile_chunk.main(["--compare=" + flags, "--iters", "2", "--calls", "1", "--out", out]) == 0
    rep = json.load(open(os.path.join(out, "profile.json")))
    assert rep["row"] == "pendulum sac/foda x1 seeds (2 runs), n=2 per run"
    assert rep["work_per_call"] == 2 * 2 * 2 and rep["unit"] == "env steps"
    assert profile_chunk.main(["--compare=--tasks=pendulum,cartpole-balance", "--out", out]) == 2


def test_kernel_kinds_from_names():
    from experiments import profile_chunk
    from experiments.profile_chunk import by_kind, kernel_kind

    assert kernel_kind("sm90_xmma_gemm_f32f32_tf32f32_f32_tn_n") == "matmul"
    assert kernel_kind("triton_gemm_dot_12") == "matmul"
    assert kernel_kind("ynn_fusion.5") == "matmul"  # the CPU's library dots
    assert kernel_kind("input_reduce_fusion_3") == "reduction"
    assert kernel_kind("loop_add_fusion_7") == "elementwise fusion"
    assert kernel_kind("Memcpy HtoD") == "memcpy/memset"
    assert kernel_kind("wrapped_transpose") == "copy/transpose"
    assert kernel_kind("zzz") == "other"
    gpu = "/device:GPU:0 / Stream #1"
    ev = [dict(name="loop_add_fusion", dur_us=3.0, where=gpu, ts=0.0), dict(name="cutlass_gemm", dur_us=9.0, where=gpu,
          ts=5.0, launch="regs:222 grid:640,1,1 block:64,1,1 occ_pct:6.25"),
          dict(name="loop_mul_fusion", dur_us=3.0, where=gpu, ts=20.0),
          dict(name="ExecuteProgram", dur_us=50.0, where="/host:CPU / python", ts=0.0)]
    k = by_kind(ev, calls=1, iters=2)  # the device thread, though the host's is busier
    assert k["thread"] == gpu
    assert k["rows"] == [dict(kind="matmul", per_iter=0.5, us_per_iter=4.5, share=0.6),
                         dict(kind="elementwise fusion", per_iter=1.0, us_per_iter=3.0, share=0.4)]
    assert k["us_per_iter"] == 7.5 and k["kernels_per_iter"] == 1.5
    assert k["active_us_per_iter"] == 7.5 and k["overlap"] == 1.0 and k["threads"] == 1
    host = by_kind([dict(ev[3], name="thunk", ts=0.0), dict(ev[3], name="inner", dur_us=20.0, ts=5.0)], calls=1, iters=1)
    assert host["thread"] == "/host:CPU / python" and host["us_per_iter"] == 70.0  # nested events summed
    assert host["overlap"] is None and host["active_us_per_iter"] is None
    assert [(r["name"], r["us_each"]) for r in k["kernels"]] == [
        ("cutlass_gemm", 9.0), ("loop_add_fusion", 3.0), ("loop_mul_fusion", 3.0)]
    assert profile_chunk._launch(k["kernels"][0]["launch"]) == "grid 640, block 64, occupancy 6.25%"
    assert profile_chunk._launch(k["kernels"][1]["launch"]) == ""


def test_kinds_are_summed_over_every_device_stream_and_their_overlap_measured():
    """Two GPU streams (concurrent command buffers): kinds summed over both; a 4 us matmul on one
    stream under a 6 us fusion on the other, then a 2 us fusion alone: 12 us of kernels, 8 active."""
    from experiments.profile_chunk import by_kind

    s1, s2 = "/device:GPU:0 / Stream #1", "/device:GPU:0 / Stream #2"
    ev = [dict(name="loop_add_fusion", dur_us=6.0, where=s1, ts=0.0), dict(name="gemm_fusion_dot", dur_us=4.0, where=s2, ts=1.0),
          dict(name="loop_add_fusion", dur_us=2.0, where=s2, ts=10.0),
          dict(name="ExecuteProgram", dur_us=50.0, where="/host:CPU / python", ts=0.0)]
    k = by_kind(ev, calls=1, iters=1)
    assert k["thread"] == "2 device threads" and k["threads"] == 2
    assert k["us_per_iter"] == 12.0 and k["active_us_per_iter"] == 8.0 and k["overlap"] == 1.5
    assert {r["kind"]: r["us_per_iter"] for r in k["rows"]} == {"elementwise fusion": 8.0, "matmul": 4.0}
    assert k["kernels_per_iter"] == 3.0


def test_profile_gaps_are_summed_by_the_work_that_ends_them():
    """device_gaps on a hand-made trace: two gaps (10 us, 30 us), one too small to count (2 us)."""
    from experiments.profile_chunk import device_gaps

    gpu, host = "/device:GPU:0 / Stream #1", "/host:CPU / python3"

    def ev(name, ts, dur, where):
        return dict(name=name, ts=float(ts), dur_us=float(dur), where=where)
    events = [ev("k1", 0, 10, gpu), ev("k2", 20, 5, gpu), ev("k3", 27, 3, gpu), ev("k2", 60, 10, gpu),
              ev("execute", 0, 100, host), ev("launchA", 15, 6, host), ev("sync", 50, 11, host)]
    g = device_gaps(events, top=5)
    assert g["thread"] == gpu and g["gaps"] == 2 and g["idle_ms"] == pytest.approx(0.040)
    assert g["span_ms"] == pytest.approx(0.070)
    assert g["by_next"] == [dict(name="k2", idle_ms=pytest.approx(0.040))]
    assert {r["name"]: r["idle_ms"] for r in g["by_host"]} == {"launchA": pytest.approx(0.010),
                                                               "sync": pytest.approx(0.030)}
    assert device_gaps([ev("x", 0, 1, host)], top=5) == {}


def test_kernel_count_prices_the_bookkeeping(tmp_path):
    """experiments.kernel_count: dropping the metrics, then the nonfinite bits, never adds kernels;
    the hand-made HLO line counts as one fusion; --peer adds Brax's SAC update as a row."""
    from experiments import kernel_count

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
    from experiments import kernel_count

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


def test_only_runs_the_rows_whose_name_matches(tmp_path):
    """--only NAME[,NAME]: the other rows are not run (nor listed)."""
    out = str(tmp_path / "b")
    assert bench.main(["--quick", "--sections", "sim", "--only", "pendulum n=4 uniform,pendulum n=4 raw",
                       "--out", out]) == 0
    names = [r["name"] for r in json.load(open(os.path.join(out, "bench.json")))["rows"]]
    assert names == ["pendulum n=4 uniform", "pendulum n=4 raw"], names
    with pytest.raises(SystemExit) as e:  # a name no row has: one clear line, exit 2
        bench.main(["--quick", "--sections", "sim", "--only", "pendulum n=5", "--out", out])
    assert e.value.code == 2


def test_steady_e2e_row_times_the_learning_only_chunk():
    """An e2e ``steady`` row: one warm-up-only chunk untimed, then learning in every timed call."""
    p = dict(env="pendulum", num_envs=4, ratio="1", ups=1.0, method="sac", steady=True)
    row = bench.bench_e2e(p, bench.QUICK, 1, bench.SpecCache())
    assert row["status"] == "ok" and row["name"] == "pendulum n=4 ups=1 steady", row
    assert row["settings"]["chunk_phase"] == "learning" and row["learning_in_timed_window"]
    assert row["warmup_chunk_s"] > 0 and row["value"] > 0


def test_cpu_peer_xla_variants_parse_and_compile_the_same_program():
    """experiments.cpu_peer's --xla-options: entries parse to typed options, malformed ones are
    one-line errors, and a program compiled with options computes what the default compile does."""
    import jax
    from experiments.cpu_peer import _CompiledWith, xla_variants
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
                         fast_size=16, warmup_steps=0, chunk_steps=4))
    states = []
    for progs in (Programs(agent, 2), _CompiledWith(agent, 2, {"xla_cpu_enable_fast_math": False})):
        s = progs.init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for("sac")]))
        states.append(progs.chunk_of(2, "learning")(s)[0])
    for a, b in zip(jax.tree_util.tree_leaves(states[0]), jax.tree_util.tree_leaves(states[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_cpu_peer_refuses_bad_updates_per_step(capsys):
    """experiments.cpu_peer --updates-per-step takes numbers >= 0: anything else is a usage error
    (exit 2) before any chunk compiles."""
    from experiments import cpu_peer

    for bad in ("1,-1", "one", ""):
        with pytest.raises(SystemExit) as e:
            cpu_peer.main(["--updates-per-step", bad, "--no-peer"])
        assert e.value.code == 2 and "--updates-per-step" in capsys.readouterr().err


def test_cpu_peer_paired_times_one_call_after_each_timed_brax_epoch(monkeypatch, capsys):
    """experiments.cpu_peer --paired: each of our chunks is called once after each of Brax's timed
    epochs (none after the compiling one), and the per-pair ratios are printed; --paired without
    Brax is a usage error."""
    from experiments import bench, cpu_peer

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
