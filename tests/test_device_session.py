"""experiments/device_session.sh: each step's outputs come back packed in one file.

The device tool returns at most 8 files from $OUT, so the script packs every
step's outputs (nested paths kept, checkpoints left out) into OUT/bundle.tgz
after each step. A stub interpreter stands in for python3 (PY=...), so no
training runs here.
"""
from __future__ import annotations

import os
import subprocess
import tarfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "device_session.sh")

STUB = """#!/bin/bash
# writes what a run writes: a nested CSV and a checkpoint under --out
prev=""
for a in "$@"; do
  if [ "$prev" = "--out" ]; then
    mkdir -p "$a/task/checkpoints/10"; echo 1,2 > "$a/task/runs.csv"; echo big > "$a/task/checkpoints/10/state"
  fi
  prev=$a
done
echo "stub ran $#"
"""


def _run(tmp_path, stage, **extra_env):
    tmp_path.mkdir(parents=True, exist_ok=True)
    stub = tmp_path / "py"
    stub.write_text(STUB)
    stub.chmod(0o755)
    env = dict(os.environ, PY=str(stub), WORK=str(tmp_path / "work"), XLA_CACHE=str(tmp_path / "cache"),
               XLA_SEED=str(tmp_path / "no_seed"), **extra_env)
    return subprocess.run(["bash", SCRIPT, stage, str(tmp_path / "out")], env=env, capture_output=True,
                          text=True, timeout=60)


def test_outputs_are_packed_without_checkpoints(tmp_path):
    proc = _run(tmp_path, "extra")
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    assert sorted(os.listdir(out)) == ["bundle.tgz", "stages.log"]
    with tarfile.open(out / "bundle.tgz") as t:
        names = {n.lstrip("./") for n in t.getnames()}
    assert {"resume/log.txt", "resume/res/task/runs.csv", "stages.log"} <= names
    assert not any("checkpoints" in n for n in names)
    assert "end   resume rc=0" in (out / "stages.log").read_text()


def test_fast_stages_run_each_step_in_its_own_process(tmp_path):
    for stage, steps, args in (
            ("fast", ("fast_e2e", "fast_foda"),
             ("--sections e2e --env-counts 16 --budget e2e=200 --max-seconds 215",
              "--e2e-method foda --budget e2e=200 --max-seconds 215")),
            ("fastlearn", ("fast_learn", "fast_sim"),
             ("--sections updates seeds --methods foda --seed-counts 32",
              "--sections sim --env-counts 1024 --budget sim=170 --max-seconds 185")),
            ("priority", ("prio_e2e", "prio_seeds", "prio_sim"),
             ("--env-counts 16 --envs humanoid", "--sections seeds --seed-counts 32",
              "--env-counts 1024 --envs cheetah-run")),
            ("priority3", ("p3_e2e",), ("humanoid n=16 ups=1 steady ahead",)),
            ("priority3b", ("p3_foda", "p3_seeds"), ("--e2e-method foda", "x32 seeds bf16 flat-adam ahead")),
            ("priority4", ("p4_sim", "p4_prof", "p4_prof_unroll"),
             ("cheetah-run n=1024 uniform", "--num-envs 16 --unroll")),
            ("priority5", ("p5_kernels", "p5_sac", "p5_sac_flat", "p5_foda", "p5_foda_flat", "p5_sim"),
             ("--e2e-method foda --e2e-variant flat-adam", "ups=1 steady flat-adam --budget",
              "ups=1 steady --budget", "cheetah-run n=1024 uniform"))):
        proc = _run(tmp_path / stage, stage)
        assert proc.returncode == 0, proc.stderr
        log = (tmp_path / stage / "out" / "stages.log").read_text()
        starts = [log.index(f"start {s} (limit") for s in steps]
        assert starts == sorted(starts)
        assert all(f"end   {s} rc=0" in log for s in steps) and all(a in log for a in args)
        with tarfile.open(tmp_path / stage / "out" / "bundle.tgz") as t:
            names = {n.lstrip("./") for n in t.getnames()}
        assert {f"{s}/res/task/runs.csv" for s in steps} <= names


def test_compare_stage_takes_extra_flags(tmp_path):
    proc = _run(tmp_path, "compare", NAME="cmp_bf16", EXTRA="--matmul-dtype=bfloat16 --update-unroll=2")
    assert proc.returncode == 0, proc.stderr
    log = (tmp_path / "out" / "stages.log").read_text()
    assert "start cmp_bf16 (limit 560s)" in log
    assert "--no-progress --out" in log and "res --matmul-dtype=bfloat16 --update-unroll=2" in log
    proc = _run(tmp_path / "s20", "compare", NAME="scale20", SEEDS="5", BUFFER="1000000")
    assert proc.returncode == 0, proc.stderr
    log = (tmp_path / "s20" / "out" / "stages.log").read_text()
    assert "--seeds=5 --steps=100000" in log and "--buffer-size=1000000 " in log


def test_unknown_stage_is_refused(tmp_path):
    proc = _run(tmp_path, "nonsense")
    assert proc.returncode == 2 and "unknown stage" in proc.stdout and " fast, fastlearn," in proc.stdout


CACHE_STUB = """#!/bin/bash
# compiles one program: writes a new entry into JAX's cache directory
mkdir -p "$JAX_COMPILATION_CACHE_DIR" && echo compiled > "$JAX_COMPILATION_CACHE_DIR/new-cache"
"""


def test_xla_cache_is_seeded_and_packed_back(tmp_path):
    """XLA_SEED's entries go into the cache before the first step; the cache comes back as xla_cache.tgz."""
    stub = tmp_path / "py"
    stub.write_text(CACHE_STUB)
    stub.chmod(0o755)
    seed = tmp_path / "seed"
    seed.mkdir()
    (seed / "old-cache").write_text("from an earlier call")
    env = dict(os.environ, PY=str(stub), WORK=str(tmp_path / "work"), XLA_CACHE=str(tmp_path / "cache"),
               XLA_SEED=str(seed))
    proc = subprocess.run(["bash", SCRIPT, "extra", str(tmp_path / "out")], env=env, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "xla cache: seeded 1 files" in (tmp_path / "out" / "stages.log").read_text()
    with tarfile.open(tmp_path / "out" / "xla_cache.tgz") as t:
        assert sorted(t.getnames()) == ["new-cache", "old-cache"]
