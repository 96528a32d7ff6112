"""Faults of the comparison suite (``python -m foda_jax.compare`` in subprocesses, tiny pendulum).

A second writer of the same ``--run-dir`` is refused (the run lock a single
run has); SIGTERM / SIGINT stop the suite at a chunk boundary with a
checkpoint and one line (exit 143 / 130), and ``--resume`` then computes
what an uninterrupted comparison does, bit for bit (CPU). docs/runs.md
("Faults") states the promises.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pandas as pd
from test_faults import ENV, one_line, read, steps_of

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 600
TINY = ["--suite=builtin", "--method=foda", "--num-seeds=2", f"--steps={STEPS}", "--hidden=16,16",
        "--batch-size=16", "--buffer-size=1000", "--fast-size=100", "--warmup=100", "--chunk-steps=100",
        "--eval-every=200", "--eval-episodes=2", "--checkpoint-every=200", "--no-progress", "--no-plots"]
TIMEOUT = 300


def start(*args) -> subprocess.Popen:
    """``python -m foda_jax.compare TINY args`` in a subprocess (text stdout and stderr captured)."""
    return subprocess.Popen([sys.executable, "-m", "foda_jax.compare", *TINY, *map(str, args)], cwd=ROOT,
                            env=ENV, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(proc: subprocess.Popen):
    """(exit code, stdout, stderr) of a started comparison; killed if it outlives TIMEOUT."""
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"still running after {TIMEOUT} s: {err[-3000:]}")
    return proc.returncode, out, err


def wait_for_rows(proc: subprocess.Popen, task_dir) -> None:
    """Wait until the comparison ``proc`` has logged its first chunk in ``task_dir``."""
    deadline = time.time() + TIMEOUT
    while not (task_dir / "metrics.csv").exists():
        assert proc.poll() is None and time.time() < deadline, "the comparison ended before the test acted"
        time.sleep(0.02)


def test_second_writer_is_refused_and_sigint_stops(tmp_path):
    """A --resume of the results folder while a comparison writes it is refused in one line (exit 2)
    and loses nothing; the first one, stopped by SIGINT, saves and exits 130 in one line. (The
    first's 2M steps only keep it running until the signal, however slow the second's start.)"""
    out = tmp_path / "out"
    first = start(f"--run-dir={out}", "--steps=2000000")
    try:
        wait_for_rows(first, out / "pendulum")
        p = subprocess.run([sys.executable, "-m", "foda_jax.compare", *TINY, "--steps=2000000",
                            f"--run-dir={out}", "--resume"], cwd=ROOT, env=ENV, text=True, capture_output=True,
                           timeout=120)  # refused at once (it used to train alongside)
        one_line(p.stderr, p.returncode, 2, f"{out} is being written by pid {first.pid}")
        assert first.poll() is None, "the second writer disturbed the first"
        first.send_signal(signal.SIGINT)
        rc, _, err = finish(first)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    line = one_line(err, rc, 130, "pendulum: stopped by SIGINT after env step", "continue with --resume")
    assert not (out / "writer.lock").exists() and not (out / "pendulum" / "writer.lock").exists()
    df = pd.read_csv(out / "pendulum" / "metrics.csv")
    assert not df.duplicated(["run", "env_steps"]).any()
    assert steps_of(out / "pendulum")[-1] == int(line.split("after env step ")[1].split(";")[0])


def test_sigterm_saves_and_resume_is_bit_identical(tmp_path):
    """SIGTERM mid-task: the suite saves at the chunk boundary, prints one line, exits 143; --resume
    finishes with the metrics.csv of an uninterrupted comparison, byte for byte."""
    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    procs = [start(f"--run-dir={straight}"), start(f"--run-dir={stopped}", "--save-on-stop-after=0")]
    try:
        wait_for_rows(procs[1], stopped / "pendulum")
        procs[1].send_signal(signal.SIGTERM)
        (rc_straight, _, err_straight), (rc, out, err) = finish(procs[0]), finish(procs[1])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert rc_straight == 0, err_straight[-3000:]
    assert "SIGTERM: stopping after this chunk" in out
    line = one_line(err, rc, 143, "pendulum: stopped by SIGTERM after env step", "saved a checkpoint at env step")
    at = int(line.split("after env step ")[1].split(";")[0])
    assert at < STEPS and steps_of(stopped / "pendulum")[-1] == at, line
    assert not (stopped / "writer.lock").exists()
    rc, _, err = finish(start(f"--run-dir={stopped}", "--resume"))
    assert rc == 0, err[-3000:]
    assert read(stopped / "pendulum" / "metrics.csv") == read(straight / "pendulum" / "metrics.csv")
