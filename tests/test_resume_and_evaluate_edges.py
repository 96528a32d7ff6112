"""Edges of ``--resume`` and ``foda_jax.evaluate`` on one tiny pendulum run (subprocesses of the CLIs).

A resume keeps the run grouping it was made with, sets an old summary.json
aside, drops the NaN test hook, and reports a corrupt checkpoint in one
line on stderr; a write failure before the first checkpoint says so; the
evaluator refuses episodes that cannot fit (exit 5) and bad flags in one
line, reads an intact checkpoint beside a damaged ``policies/runs.json``,
and reads the newest checkpoint again when a writer prunes the one it
chose (docs/runs.md, docs/policies.md).
"""
from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys

import pytest
from test_cli_errors import snapshot
from test_faults import BASE, ENV, HALF, cli, made_runs, one_line, steps_of

from foda_jax import policy as policy_lib
from foda_jax.runner.rundir import checkpoint

STEPS = HALF  # the shared run's length: 400


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished 400-step run with checkpoints 200 and 400, and its summary.json: test_faults.py's
    HALF-step run of the same flags, made once per session (read here only; tests change copies)."""
    _, d = made_runs(tmp_path_factory)
    assert steps_of(d) == [200, 400] and (d / "summary.json").exists()
    return d


def evaluate(*args, preexec=None):
    """``python -m foda_jax.evaluate args``: (exit code, stdout, stderr)."""
    p = subprocess.run([sys.executable, "-m", "foda_jax.evaluate", *map(str, args)], env=ENV, text=True,
                       capture_output=True, timeout=300, preexec_fn=preexec)
    return p.returncode, p.stdout, p.stderr


# --- resume --------------------------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--no-group-runs", "--group-runs"])
def test_resume_refuses_another_run_grouping(finished, tmp_path, flag):
    d = shutil.copytree(finished, tmp_path / "run")
    saved = json.loads((d / "run_info.json").read_text())["layout"]["group_runs"]
    if (flag == "--group-runs") == bool(saved):
        pytest.skip(f"the backend saved group_runs={saved}, which {flag} keeps")
    before = snapshot(d)
    rc, _, err = cli("--resume", d, "--steps", 600, "--no-progress", flag)
    one_line(err, rc, 2, "cannot change group_runs", flag)
    assert snapshot(d) == before


def test_resume_step_of_a_finished_run_sets_its_summary_aside(finished, tmp_path):
    d = shutil.copytree(finished, tmp_path / "run")
    old = (d / "summary.json").read_bytes()
    rc, out, err = cli("--resume", d, "--resume-step", 200, "--no-progress", "--debug-nan-at-step", 300)
    assert rc == 3, err[-3000:]  # the redone end never comes: the old result must not stand for it
    assert "moved the old summary.json to discarded/" in out
    assert not (d / "summary.json").exists(), "a summary of the discarded end is in place"
    kept = [os.path.join(r, n) for r, _, files in os.walk(d / "discarded") for n in files if n == "summary.json"]
    assert len(kept) == 1 and open(kept[0], "rb").read() == old


def test_a_debug_nan_stop_resumes_to_the_end(finished, tmp_path):
    d = tmp_path / "run"
    rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", d, "--debug-nan-at-step", 300)
    one_line(err, rc, 3, "non-finite", "last good checkpoint: env step 200")
    rc, _, err = cli("--resume", d, "--no-progress")
    assert rc == 0, err[-3000:]
    assert steps_of(d)[-1] == STEPS
    assert (d / "metrics.csv").read_bytes() == (finished / "metrics.csv").read_bytes()


def test_a_corrupt_checkpoint_is_one_line_on_stderr(finished, tmp_path):
    """No asyncio "Event loop is closed" tracebacks around the line, in three tries."""
    dirs = [shutil.copytree(finished, tmp_path / f"run{i}") for i in range(3)]  # one lock each
    for d in dirs:
        state = d / "checkpoints" / str(STEPS) / "state"
        data_files = [p for p in state.rglob("*") if p.is_file() and p.parent.name == "d"]  # ocdbt's data
        victim = max(data_files or [p for p in state.rglob("*") if p.is_file()], key=lambda p: p.stat().st_size)
        data = victim.read_bytes()
        victim.write_bytes(data[: len(data) // 2])
    procs = [subprocess.Popen([sys.executable, "-m", "foda_jax.train", "--resume", str(d), "--no-progress"],
                              env=ENV, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE) for d in dirs]
    for p in procs:
        _, err = p.communicate(timeout=300)
        one_line(err, p.returncode, 2, f"checkpoint {STEPS}", "corrupt", "--resume-step 200")


def test_a_write_failure_before_the_first_checkpoint_says_there_is_none(tmp_path):
    d = tmp_path / "run"
    limit = 30_000  # bytes: the logs fit, the first checkpoint does not
    rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", d, "--compile-cache", "off",
                     preexec=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    line = one_line(err, rc, 4, "file too large", "no checkpoint was saved yet", "starts the run again")
    assert "earlier checkpoints are intact" not in line
    rc, out, err = cli("--resume", d, "--no-progress")
    assert rc == 0 and "restarting from env step 0" in out, err[-3000:]


# --- evaluate ------------------------------------------------------------------------------------
def test_evaluate_refuses_episodes_that_cannot_fit(finished):
    limit = 8 << 30  # an address-space limit: the check refuses before anything is allocated
    rc, _, err = evaluate(finished, "--episodes", 100_000_000,
                          preexec=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    one_line(err, rc, 5, "--eval-episodes 100000000", "use fewer --eval-episodes")


@pytest.mark.parametrize("value", ["abc", "1.5"])
def test_evaluate_bad_episodes_is_one_line(finished, value):
    rc, _, err = evaluate(finished, "--episodes", value)
    one_line(err, rc, 2, "--episodes", "expected an integer", repr(value))


def test_a_damaged_runs_json_blocks_no_checkpoint(finished, tmp_path):
    d = shutil.copytree(finished, tmp_path / "run")
    (d / "policies" / "runs.json").write_text('{"labels": [')
    rc, out, err = evaluate(d, "--episodes", 2)
    assert rc == 0, err[-3000:]
    assert out.count(f"env step {STEPS:>9d}") == 2


def test_load_policy_reads_the_newest_again_when_a_writer_prunes(finished, tmp_path, monkeypatch):
    """--keep 1 beside a reader: checkpoint 400 is saved and 200, the one the reader chose, deleted."""
    d = shutil.copytree(finished, tmp_path / "run")
    newer = shutil.move(d / "checkpoints" / "400", tmp_path / "400")
    read, calls = checkpoint.read_actor, []

    def pruned_meanwhile(run_dir, step=None):
        calls.append(step)
        if len(calls) == 1:  # listed 200 as the newest; then the writer saved 400 and pruned 200
            shutil.move(newer, d / "checkpoints" / "400")
            shutil.rmtree(d / "checkpoints" / "200")
            return read(run_dir, 200)
        return read(run_dir, step)
    monkeypatch.setattr(checkpoint, "read_actor", pruned_meanwhile)
    pi = policy_lib.load_policy(str(d), run=0)
    assert pi.env_step == STEPS and len(calls) == 2


def test_load_policy_says_a_writer_is_pruning(finished, tmp_path, monkeypatch):
    d = shutil.copytree(finished, tmp_path / "run")

    def always_pruned(run_dir, step=None):
        n = len(os.listdir(d / "checkpoints"))
        (d / "checkpoints" / f"{1000 + n}").mkdir()  # each try finds the listing changed
        raise checkpoint.CheckpointError(f"{run_dir} has no checkpoint at env step {step}")
    monkeypatch.setattr(checkpoint, "read_actor", always_pruned)
    with pytest.raises(checkpoint.ConfigError, match="a training run is writing and pruning it"):
        policy_lib.load_policy(str(d), run=0, source="checkpoint")
