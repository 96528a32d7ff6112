"""Fault injection against the real CLI, continued (``python -m foda_jax.train`` in subprocesses):
SIGTERM and SIGINT, a file-size limit during a save, outside one and on TensorBoard events, an
address-space limit, and bad flags. Each asserts the exit code, the one line the CLI prints, and,
where the run goes on, that it equals the uninterrupted reference run bit for bit (CPU).

Split from tests/test_faults.py (whose helpers and shared runs it uses) so the two halves run on
different test workers. The promises tested here are listed in docs/runs.md ("Faults").
"""
from __future__ import annotations

import os
import resource
import shutil
import signal
import subprocess
import sys
import time

import pytest
from test_cli_errors import snapshot
from test_faults import (BASE, ENV, STEPS, TIMEOUT, assert_same_run, cli, copy, finish, one_line,  # noqa: F401
                         resume_equals, runs, start, steps_of)


# --- signals -----------------------------------------------------------------------------------
def _signal_mid_run(d, signum, times=1, *flags):
    """Start a long run in ``d``, send ``signum`` ``times`` once it has logged a chunk; (rc, out, err)."""
    p = start(BASE + ["--steps", 4 * STEPS, "--run-dir", d, *flags])
    deadline = time.time() + TIMEOUT
    while not (d / "metrics.csv").exists():
        assert p.poll() is None and time.time() < deadline, "the run ended before the signal"
        time.sleep(0.02)
    for _ in range(times):
        p.send_signal(signum)
    return finish(p)


@pytest.mark.parametrize("signum, code, save_after", [(signal.SIGTERM, 143, 0), (signal.SIGINT, 130, 600)])
def test_signal_stops_then_resume_is_bit_identical(runs, tmp_path, signum, code, save_after):
    """The run stops at the end of its chunk; with --save-on-stop-after 0 it always saves there, with
    600 s it keeps a checkpoint younger than that instead. Either way the resume loses nothing."""
    ref, _ = runs
    d = tmp_path / "run"
    rc, _, err = _signal_mid_run(d, signum, 1, "--save-on-stop-after", save_after)
    name = signal.Signals(signum).name
    line = one_line(err, rc, code, f"stopped by {name} after env step", "continue with --resume")
    at = int(line.split("after env step ")[1].split(";")[0])
    assert at < STEPS, "stopped too late for this test"
    if save_after == 0 or "saved a checkpoint" in line:
        assert f"saved a checkpoint at env step {at}" in line and steps_of(d)[-1] == at
    else:
        kept = int(line.split("kept the recent checkpoint at env step ")[1].split(",")[0])
        assert kept < at and steps_of(d)[-1] == kept
    resume_equals(d, ref)


def test_second_signal_exits_at_once(tmp_path):
    """The first SIGTERM is acknowledged on stdout; a second one, sent then, ends the process at once."""
    d = tmp_path / "run"
    p = start(BASE + ["--steps", 4 * STEPS, "--run-dir", d, "--save-on-stop-after", 0])
    deadline = time.time() + TIMEOUT
    while not (d / "metrics.csv").exists():
        assert p.poll() is None and time.time() < deadline, "the run ended before the signal"
        time.sleep(0.02)
    p.send_signal(signal.SIGTERM)
    seen = ""
    while "SIGTERM: stopping after this chunk" not in seen:
        line = p.stdout.readline()
        assert line, "no acknowledgement of the first signal"
        seen += line
    p.send_signal(signal.SIGTERM)
    rc, _, err = finish(p)
    one_line(err, rc, 143, "SIGTERM again: exited at once, nothing saved")
    assert not (d / "writer.lock").exists(), "the lock outlived its run"


# --- the machine refuses ------------------------------------------------------------------------
def _file_size_limit(n: int):
    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))


def test_file_size_limit_during_a_save(runs, tmp_path):
    """The save at STEPS hits a file-size limit: one line, exit 4, no tmp dir, earlier checkpoints intact."""
    ref, half = runs
    d = copy(half, tmp_path)
    kept = snapshot(d / "checkpoints")
    # its own copy of the compilation cache: JAX's cache writes are not atomic, and under the limit
    # they leave truncated entries that would make later runs warn and compile again
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    rc, _, err = cli("--resume", d, "--steps", STEPS, "--no-progress", "--compile-cache", cache,
                     preexec=_file_size_limit(20_000))
    one_line(err, rc, 4, f"checkpoint {STEPS}", "file too large")
    after = snapshot(d / "checkpoints")
    assert after == kept, ("a failed save left or changed files in checkpoints/",
                           sorted(set(after) ^ set(kept)), [k for k in kept if after.get(k) != kept[k]])
    resume_equals(d, ref)


def test_file_size_limit_outside_a_save(tmp_path):
    """run_info.json cannot be written: one line, exit 4, no half-written file left behind."""
    d = tmp_path / "run"
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", d, "--compile-cache", cache,
                     preexec=_file_size_limit(1_000))
    one_line(err, rc, 4, "file too large")
    assert os.listdir(d) == [], os.listdir(d)


def _file_size_limit_xfsz_ignored(n: int):
    """A preexec_fn: file-size limit ``n`` bytes, SIGXFSZ ignored (a write past it fails with EFBIG)."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))
    return limit


def test_tensorboard_write_failure_exits_4(runs, tmp_path):
    """The TensorBoard events hit a file-size limit mid-run: one line, exit 4 within a bounded
    time (tensorboardX's writer thread used to die of it and leave training blocked for good,
    lock held), the earlier checkpoints intact; --resume then finishes the run bit-identically."""
    ref, half = runs
    d = copy(half, tmp_path)
    kept = snapshot(d / "checkpoints")
    cache = shutil.copytree(ENV["JAX_COMPILATION_CACHE_DIR"], tmp_path / "xla")
    # no save before the end (never reached): each run's events file (about 1.5 kB a chunk) passes
    # 16 kB after some 10 chunks, while metrics.csv (2 rows of 0.5 kB a chunk) stays below it
    argv = [sys.executable, "-m", "foda_jax.train", "--resume", str(d), "--steps", str(4 * STEPS),
            "--checkpoint-every", "0", "--no-progress", "--compile-cache", str(cache)]
    p = subprocess.run(argv, env=ENV, text=True, capture_output=True, timeout=180,
                       preexec_fn=_file_size_limit_xfsz_ignored(16_000))
    one_line(p.stderr, p.returncode, 4, "TensorBoard", "file too large")
    assert snapshot(d / "checkpoints") == kept
    resume_equals(d, ref)


def test_address_space_limit_is_refused_before_allocating(tmp_path):
    """Buffers that fit physical RAM but not ``ulimit -v`` (with a save's host copy) are refused up front."""
    limit = 4 << 30
    rc, _, err = cli(*BASE, "--num-seeds", 1, "--buffer-size", 30_000_000, "--steps", STEPS,
                     "--run-dir", tmp_path / "run", preexec=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    one_line(err, rc, 2, "replay buffers need", "ulimit -v")
    assert not (tmp_path / "run").exists()


# --- bad input: one line, exit 2, nothing written ---------------------------------------------------
def bad_inputs(tmp_path, half_copy):
    """(name, argv, words the error line must contain)."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    fresh = BASE + ["--steps", STEPS, "--run-dir", tmp_path / "never"]
    return [
        ("steps", fresh + ["--steps", "abc"], ["--steps", "integer", "'abc'"]),
        ("gamma", fresh + ["--gamma", "x"], ["--gamma", "number", "'x'"]),
        ("hidden", fresh + ["--hidden", "a,b"], ["--hidden", "integers", "'a,b'"]),
        ("ups-inf", fresh + ["--updates-per-step", "inf"], ["--updates-per-step", "finite", "inf"]),
        ("ups-nan", fresh + ["--updates-per-step", "nan"], ["--updates-per-step", "finite", "nan"]),
        ("seed", fresh + ["--seed", "99999999999"], ["--seed", "99999999999"]),
        ("eta0-empty", fresh + ["--eta0", ",,"], ["--eta0", "',,'"]),
        ("eta0-inf", fresh + ["--eta0", "inf"], ["--eta0", "finite", "inf"]),
        ("eta0-dup", fresh + ["--eta0", "5,5"], ["--eta0", "twice"]),
        ("temp-dup", fresh + ["--lfiw-temp", "2,2"], ["--lfiw-temp", "twice"]),
        ("actor-lr", fresh + ["--actor-lr", "-0.001"], ["--actor-lr", "-0.001"]),
        ("critic-lr", fresh + ["--critic-lr", "0"], ["--critic-lr", "0"]),
        ("dir-is-file", BASE + ["--run-dir", a_file], ["--run-dir", str(a_file)]),
        ("dir-under-file", BASE + ["--run-dir", a_file / "sub"], ["--run-dir", str(a_file / "sub")]),
        ("devices", ["--resume", half_copy, "--steps", STEPS, "--devices", 4, "--no-progress"],
         ["--devices 4"]),
    ]


def test_bad_inputs(runs, tmp_path):
    _, half = runs
    d = copy(half, tmp_path, "half")
    before = snapshot(d)
    cases = bad_inputs(tmp_path, d)
    for i in range(0, len(cases), 4):  # a few at a time: each costs seconds of imports
        group = cases[i:i + 4]
        procs = [start(argv) for _, argv, _ in group]
        for (name, _, words), p in zip(group, procs):
            rc, _, err = finish(p)
            line = one_line(err, rc, 2, *words)
            assert line.startswith("error: "), (name, line)
    assert snapshot(d) == before, "a refused resume changed the run directory"
    assert not (tmp_path / "never").exists(), "a refused fresh run created its run directory"


def test_unwritable_run_dir(tmp_path):
    """A run dir that cannot be created: one line, exit 2. In a read-only directory; as root,
    who writes into those, under sysfs, where nobody may create a directory."""
    if os.geteuid() == 0:
        if not os.path.isdir("/sys/kernel"):
            pytest.skip("root writes into read-only directories, and there is no sysfs")
        rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", "/sys/foda_jax_unwritable/run")
        one_line(err, rc, 2, "--run-dir", "cannot create it")
        assert not os.path.exists("/sys/foda_jax_unwritable")
        return
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        rc, _, err = cli(*BASE, "--steps", STEPS, "--run-dir", ro / "run")
        one_line(err, rc, 2, "--run-dir", "ermission denied")
    finally:
        ro.chmod(0o755)
