"""experiments/gpu_bench.sh: stage names, command lines and packed outputs, checked on the CPU.

A stub interpreter stands in for python3 (PY=...): it records its arguments
and writes what a run writes under --out / --run-dir, so no training or
benchmark runs here.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import tarfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "experiments", "gpu_bench.sh")

STUB = """#!/bin/bash
# writes what a run writes: a nested CSV, a checkpoint and a policy export under --out or --run-dir
prev=""
for a in "$@"; do
  if [ "$prev" = "--out" ] || [ "$prev" = "--run-dir" ]; then
    mkdir -p "$a/task/checkpoints/10"; echo 1,2 > "$a/task/runs.csv"; echo big > "$a/task/checkpoints/10/state"
    mkdir -p "$a/task/policies/sac-seed0/10"; echo '{}' > "$a/task/policies/sac-seed0/best.json"
    echo '{}' > "$a/task/policies/sac-seed0/10/policy.json"; echo big > "$a/task/policies/sac-seed0/10/actor.npz"
  fi
  prev=$a
done
echo "stub ran $#"
"""

STAGES = ("train", "learner", "seeds", "sim", "e2e", "wide", "peer", "cmdbuf", "kernels", "profile", "prof20",
          "xla20", "sched", "groups", "resume",
          "rho", "compare", "dmc20", "rate20", "maze", "quick")


def _run(tmp_path, *args, stub=STUB, **extra_env):
    """Runs the script with the stub interpreter; returns the CompletedProcess."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    py = tmp_path / "py"
    py.write_text(stub)
    py.chmod(0o755)
    env = {**os.environ, "PY": str(py), "WORK": str(tmp_path / "work"), "XLA_CACHE": str(tmp_path / "cache"),
           "XLA_SEED": str(tmp_path / "no_seed"), **extra_env}
    return subprocess.run(["bash", SCRIPT, *args], env=env, capture_output=True, text=True, timeout=60)


def _stages_log(tmp_path):
    return (tmp_path / "out" / "stages.log").read_text()


def test_script_parses():
    assert subprocess.run(["bash", "-n", SCRIPT], capture_output=True).returncode == 0


def test_list_names_every_stage_and_no_work_process_words(tmp_path):
    proc = _run(tmp_path, "list")
    assert proc.returncode == 0
    listed = [line.split()[0] for line in proc.stdout.splitlines()[1:] if line and not line.startswith(" ")]
    assert tuple(listed) == STAGES
    text = open(SCRIPT).read().lower()
    for pattern in (r"priority", r"session", r"device\s+call", r"ahead", r"unroll"):
        assert not re.search(pattern, text), pattern


def test_unknown_stage_and_bad_steps_exit_2_with_a_message(tmp_path):
    proc = _run(tmp_path, "nonsense", str(tmp_path / "out"))
    assert proc.returncode == 2 and "unknown stage 'nonsense'" in proc.stderr and "compare" in proc.stderr
    assert not (tmp_path / "out").exists()
    proc = _run(tmp_path, "compare", str(tmp_path / "out"), "many")
    assert proc.returncode == 2 and "STEPS must be a positive integer" in proc.stderr
    assert _run(tmp_path).returncode == 2


def test_outputs_are_packed_without_checkpoints(tmp_path):
    proc = _run(tmp_path, "resume", str(tmp_path / "out"))
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "out"
    assert sorted(os.listdir(out)) == ["bundle.tgz", "stages.log"]
    with tarfile.open(out / "bundle.tgz") as t:
        names = {n.lstrip("./") for n in t.getnames()}
    assert {"resume/log.txt", "resume/res/task/runs.csv", "stages.log"} <= names
    assert not any("checkpoints" in n for n in names)
    policies = "resume/res/task/policies/sac-seed0/"
    assert {policies + "best.json", policies + "10/policy.json"} <= names and policies + "10/actor.npz" not in names
    assert "end   resume rc=0" in _stages_log(tmp_path) and "stage resume done" in _stages_log(tmp_path)


def test_each_invocation_gets_its_own_work_dir_by_default(tmp_path):
    """Without WORK, a second stage on the same machine does not find the first one's run dirs."""
    dirs = []
    for k in (1, 2):
        proc = _run(tmp_path, "resume", str(tmp_path / f"out{k}"), WORK="")
        assert proc.returncode == 0, proc.stderr
        start = next(x for x in (tmp_path / f"out{k}" / "stages.log").read_text().splitlines() if "start resume" in x)
        dirs.append(re.search(r"--out (\S+)/resume/res", start).group(1))
    for d in dirs:
        shutil.rmtree(d, ignore_errors=True)
    assert dirs[0] != dirs[1] and all(d.startswith("/tmp/foda_work.") for d in dirs), dirs


def test_a_step_past_its_timeout_still_leaves_its_outputs(tmp_path):
    """STEP_LIMIT stops the step (rc 124); what it wrote is packed and the stage still finishes."""
    slow = STUB.replace('echo "stub ran $#"', 'exec sleep 30')
    proc = _run(tmp_path, "resume", str(tmp_path / "out"), stub=slow, STEP_LIMIT="2")
    assert proc.returncode == 0, proc.stderr
    log = _stages_log(tmp_path)
    assert "start resume (limit 2s)" in log and "end   resume rc=124" in log and "stage resume done" in log
    with tarfile.open(tmp_path / "out" / "bundle.tgz") as t:
        names = {n.lstrip("./") for n in t.getnames()}
    assert "resume/res/task/runs.csv" in names and not any("checkpoints" in n for n in names)


def test_e2e_stage_runs_one_process_per_method_and_variant(tmp_path):
    proc = _run(tmp_path, "e2e", str(tmp_path / "out"))
    assert proc.returncode == 0, proc.stderr
    log = _stages_log(tmp_path)
    steps = ("e2e_sac", "e2e_sac_flat_adam", "e2e_foda", "e2e_foda_flat_adam")
    starts = [log.index(f"start {s} (limit") for s in steps]
    assert starts == sorted(starts) and all(f"end   {s} rc=0" in log for s in steps)
    assert "--e2e-method foda --e2e-variant flat-adam" in log
    assert '--only humanoid n=16 ups=1 steady flat-adam --budget' in log
    with tarfile.open(tmp_path / "out" / "bundle.tgz") as t:
        names = {n.lstrip("./") for n in t.getnames()}
    assert {f"{s}/res/task/runs.csv" for s in steps} <= names


def test_compare_stage_uses_the_shared_flag_names_from_env_vars(tmp_path):
    proc = _run(tmp_path, "compare", str(tmp_path / "out"), "2000000", NAME="scale20", METHOD="sac,foda",
                NUM_SEEDS="5", NUM_ENVS="16", BUFFER="1000000", TASKS="walker-run",
                EXTRA="--matmul-dtype=bfloat16 --eta0=5")
    assert proc.returncode == 0, proc.stderr
    log = _stages_log(tmp_path)
    assert "start scale20 (limit 560s)" in log
    for part in ("--tasks=walker-run", "--method=sac,foda", "--num-seeds=5", "--steps=2000000", "--num-envs=16",
                 "--buffer-size=1000000", "--chunk-steps=100000", "--eval-every=200000",
                 f"--run-dir {tmp_path}/work/scale20/res --matmul-dtype=bfloat16 --eta0=5"):
        assert part in log, part
    assert "--methods" not in log and "--seeds=" not in log and "--out " not in log
    proc = _run(tmp_path / "default", "compare", str(tmp_path / "default" / "out"))
    log = _stages_log(tmp_path / "default")
    assert proc.returncode == 0 and "--method=sac,lfiw,remert,foda --num-seeds=3 --steps=100000" in log
    assert "--buffer-size=150000" in log


def test_dmc20_stage_runs_the_five_methods_with_warmup_equal_to_the_chunk(tmp_path):
    proc = _run(tmp_path, "dmc20", str(tmp_path / "out"), TASKS="walker-run", EXTRA="--train-metrics=last")
    assert proc.returncode == 0, proc.stderr
    line = [x for x in _stages_log(tmp_path).splitlines() if "start dmc20" in x][0]
    for flag in ("--tasks=walker-run", "--method=sac,lfiw,remert,foda,foda-lr", "--num-seeds=5", "--steps=400000",
                 "--num-envs=16", "--warmup=10000", "--chunk-steps=10000", "--max-minutes=7.6", "(limit 540s)",
                 "--train-metrics=last"):
        assert flag in line, flag


def test_dmc20_stage_runs_several_tasks_side_by_side(tmp_path):
    proc = _run(tmp_path, "dmc20", str(tmp_path / "out"), TASKS="cheetah-run,walker-run")
    assert proc.returncode == 0, proc.stderr
    log = _stages_log(tmp_path)
    for task in ("cheetah-run", "walker-run"):
        line = [x for x in log.splitlines() if f"start dmc20_{task}" in x][0]
        assert f"--tasks={task} " in line and "XLA_PYTHON_CLIENT_MEM_FRACTION=0.45" in line, line
        assert f"end   dmc20_{task} rc=0" in log
    with tarfile.open(tmp_path / "out" / "bundle.tgz") as tar:
        names = tar.getnames()
    assert {"./dmc20_cheetah-run/res/task/runs.csv", "./dmc20_walker-run/res/task/runs.csv"} <= set(names), names
    assert not [n for n in os.listdir(tmp_path / "out") if n.startswith(".bundle")]


def test_rate20_stage_runs_one_process_per_variant(tmp_path):
    proc = _run(tmp_path, "rate20", str(tmp_path / "out"), VARIANTS="float32:mean bfloat16:last")
    assert proc.returncode == 0, proc.stderr
    log = _stages_log(tmp_path)
    starts = [x for x in log.splitlines() if "start rate20_" in x]
    assert len(starts) == 2 and "rate20_float32_mean (limit 250s)" in starts[0], starts
    assert "--matmul-dtype=float32 --train-metrics=mean" in starts[0]
    assert "--matmul-dtype=bfloat16 --train-metrics=last" in starts[1]
    for flag in ("--method=sac,lfiw,remert,foda", "--num-seeds=5", "--steps=24000", "--buffer-size=1000000",
                 "--warmup=4000", "--chunk-steps=4000", "--num-envs=16"):
        assert flag in starts[1], flag


def test_rate20_stage_takes_the_envs_per_run_and_extra_flags(tmp_path):
    proc = _run(tmp_path, "rate20", str(tmp_path / "out"), VARIANTS="float32:last", NUM_ENVS="32",
                EXTRA="--precompile --seed=3")
    assert proc.returncode == 0, proc.stderr
    start = [x for x in _stages_log(tmp_path).splitlines() if "start rate20_" in x]
    assert len(start) == 1 and "--num-envs=32 " in start[0] and start[0].endswith("--precompile --seed=3"), start


ENV_STUB = STUB.replace('echo "stub ran $#"', 'echo "flags=${XLA_FLAGS:-none} prng=${JAX_DEFAULT_PRNG_IMPL:-none}"')


def test_xla20_stage_runs_one_process_per_set_with_its_env(tmp_path):
    sets = "default;XLA_FLAGS=--xla_gpu_triton_gemm_any=true;XLA_FLAGS=--a=1 JAX_DEFAULT_PRNG_IMPL=rbg"
    proc = _run(tmp_path, "xla20", str(tmp_path / "out"), stub=ENV_STUB, XLA_SETS=sets, XLA_LIMIT="50",
                XLA_FLAGS="")
    assert proc.returncode == 0, proc.stderr
    starts = [x for x in _stages_log(tmp_path).splitlines() if "start xla20_" in x]
    assert [x.split("start ")[1].split()[0] for x in starts] == ["xla20_1", "xla20_2", "xla20_3"]
    assert all("(limit 50s)" in x and "--only foda 256x256 x20 seeds last" in x and "--seed-variants last" in x
               for x in starts), starts
    with tarfile.open(tmp_path / "out" / "bundle.tgz") as t:
        logs = {k: t.extractfile(f"./xla20_{k}/log.txt").read().decode() for k in (1, 2, 3)}
        listed = t.extractfile("./xla20_sets.txt").read().decode().splitlines()
    assert "flags=none prng=none" in logs[1]
    assert "flags=--xla_gpu_triton_gemm_any=true prng=none" in logs[2]
    assert "flags=--a=1 prng=rbg" in logs[3]
    assert listed == ["1 default", "2 XLA_FLAGS=--xla_gpu_triton_gemm_any=true",
                      "3 XLA_FLAGS=--a=1 JAX_DEFAULT_PRNG_IMPL=rbg"]


def test_prof20_stage_profiles_the_learner_twice_and_the_program(tmp_path):
    proc = _run(tmp_path, "prof20", str(tmp_path / "out"))
    assert proc.returncode == 0, proc.stderr
    starts = [x for x in _stages_log(tmp_path).splitlines() if "start prof20_" in x]
    assert len(starts) == 3 and "--learner-runs 20 --method foda --calls" in starts[0]
    assert "--variant last" in starts[1] and "--variant" not in starts[0]
    assert "--compare=--suite=dmc --tasks=cheetah-run --method=sac,lfiw,remert,foda --num-seeds=5" in starts[2]
    assert "--train-metrics=last" in starts[2]


def test_every_stage_runs_to_the_end_with_the_stub(tmp_path):
    for stage in STAGES:
        proc = _run(tmp_path / stage, stage, str(tmp_path / stage / "out"), "20000")
        assert proc.returncode == 0, (stage, proc.stderr)
        log = _stages_log(tmp_path / stage)
        assert f"stage {stage} done" in log and " rc=0 " in log and " rc=1" not in log, stage


CACHE_STUB = """#!/bin/bash
# compiles one program: writes a new entry into JAX's cache directory
mkdir -p "$JAX_COMPILATION_CACHE_DIR" && echo compiled > "$JAX_COMPILATION_CACHE_DIR/new-cache"
"""


def test_xla_cache_is_seeded_and_packed_back(tmp_path):
    """XLA_SEED's entries go into the cache before the first step; the cache comes back as xla_cache.tgz."""
    seed = tmp_path / "seed"
    seed.mkdir(parents=True)
    (seed / "old-cache").write_text("from an earlier machine")
    proc = _run(tmp_path, "kernels", str(tmp_path / "out"), stub=CACHE_STUB, XLA_SEED=str(seed))
    assert proc.returncode == 0, proc.stderr
    assert "xla cache: seeded 1 files" in _stages_log(tmp_path)
    with tarfile.open(tmp_path / "out" / "xla_cache.tgz") as t:
        assert sorted(t.getnames()) == ["new-cache", "old-cache"]
