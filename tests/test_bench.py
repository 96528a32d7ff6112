"""experiments.bench in --quick mode (CPU, tiny sizes, pendulum): table and JSON, every section.

Numbers are not checked (they depend on the machine); only that every
section produced its rows, timed rows are complete, and nothing retraced.
"""
from __future__ import annotations

import importlib.util
import json
import os

import pytest

from experiments import bench
from foda_jax import train


# Quick mode, trimmed to one row per learner program (sac; 2 seeds; 1 env) and to one
# hidden layer (--tiny) so the test compiles only a few, smaller programs (about 190 s cold
# under a load of 3 on a 2-core CPU with two layers; less with the persistent cache); the
# other methods' learners are tested in tests/test_methods.py.
ARGV = ["--quick", "--tiny", "--methods", "sac", "--seed-counts", "2", "--env-counts", "1"]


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
    assert sz.hiddens == ((16,),) and bench.QUICK.hiddens == ((16, 16),)  # --tiny: the sizes, not quick mode's
    assert [r["name"].split()[-1] for r in by_section["updates"]] == ["16", "flat-adam", "bf16"]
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
    methods' learners. Union: one group with all of them, as foda-compare compiles it."""
    assert bench.comparison_groups(2, grouped=False) == [
        (frozenset({"disc", "value", "remert"}), ["sac", "sac", "lfiw", "lfiw", "remert", "remert", "foda", "foda"])]
    assert bench.comparison_groups(1, grouped=True) == [
        (frozenset(), ["sac"]), (frozenset({"disc", "remert"}), ["lfiw", "remert"]),
        (frozenset({"disc", "value"}), ["foda"])]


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


def test_run_limit_is_the_max_seconds_flag(capsys):
    """The whole run's limit: --max-seconds, else 510 s in full mode and none with --quick; <= 0 exits 2."""
    p = bench.parser()
    assert bench.run_limit(p.parse_args([])) == 510.0
    assert bench.run_limit(p.parse_args(["--quick"])) >= 1e9
    assert bench.run_limit(p.parse_args(["--quick", "--max-seconds", "90"])) == 90.0
    with pytest.raises(SystemExit) as e:
        bench.main(["--quick", "--max-seconds", "0"])
    assert e.value.code == 2 and "--max-seconds must be > 0" in capsys.readouterr().err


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


def test_kernel_kinds_from_names():
    from experiments.diagnostics import profile_chunk
    from experiments.diagnostics.profile_chunk import by_kind, kernel_kind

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
    from experiments.diagnostics.profile_chunk import by_kind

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
    from experiments.diagnostics.profile_chunk import device_gaps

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
