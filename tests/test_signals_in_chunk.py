"""SIGTERM / SIGINT while XLA runs a program (subprocesses).

Python runs signal handlers only between bytecodes, so a main thread
inside an XLA call would hear nothing until it returns. Here the first
signal must be acknowledged while the call still runs, and a second one
must end the process there: a program that never returns (a
:class:`foda_jax.runner.preempt.StopOnSignal` around it), and the real
CLI whose one chunk is its whole, very long run, with the run directory's
lock released and no checkpoint touched (docs/runs.md, "Faults").
"""
from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest

from test_faults import ENV, one_line

# One chunk of a million env steps: about half an hour on two CPU cores, so a run that
# handled signals only between chunks would not answer within the deadline below.
LONG = ["--env", "pendulum", "--method", "foda", "--num-seeds", "2", "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--eval-episodes", "2", "--no-progress", "--steps", "1000000", "--chunk-steps", "1000000"]
DEADLINE_S = 240  # a bound on waiting, never a measured time: the answer comes in milliseconds


def caught(pid: int, signum: int) -> bool:
    """Whether process ``pid`` has a handler for ``signum`` (its /proc status SigCgt mask)."""
    with open(f"/proc/{pid}/status") as f:
        mask = next(line for line in f if line.startswith("SigCgt:")).split()[1]
    return bool(int(mask, 16) >> (signum - 1) & 1)


def lines_of(stream) -> "queue.Queue[str]":
    """The lines of ``stream``, read by a thread (so a wait for one can give up)."""
    q: queue.Queue = queue.Queue()

    def read():
        for line in stream:
            q.put(line)
        q.put("")
    threading.Thread(target=read, daemon=True).start()
    return q


def wait_for_line(q: "queue.Queue[str]", text: str) -> None:
    """Read lines from ``q`` until one contains ``text``; fail at the stream's end or the deadline."""
    seen, end = [], time.monotonic() + DEADLINE_S
    while True:
        try:
            line = q.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            pytest.fail(f"no {text!r} while the chunk ran; stdout so far: {''.join(seen)[-2000:]}")
        assert line, f"the run ended without {text!r}: {''.join(seen)[-2000:]}"
        seen.append(line)
        if text in line:
            return


# A StopOnSignal around an XLA program that never ends (v + 1 stops growing at 2**24); its first
# iteration says "inside XLA" through a host callback, so the signals land inside the call.
ENDLESS = """
import jax, jax.numpy as jnp
from foda_jax.runner import preempt

def body(v):
    jax.lax.cond(v == 0, lambda: jax.debug.callback(lambda: print("inside XLA", flush=True)), lambda: None)
    return v + 1.0

with preempt.StopOnSignal():
    jax.jit(lambda x: jax.lax.while_loop(lambda v: v > -1.0, body, x))(jnp.float32(0)).block_until_ready()
print("the program returned", flush=True)
"""


@contextlib.contextmanager
def killed_on_exit(p):
    """Kill subprocess ``p`` on the way out if it still runs (a failed wait leaves no orphan)."""
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def signal_twice(p, out, signum):
    """Send ``signum``, wait for its acknowledgement on stdout, send it again; (name, stderr)."""
    name = signal.Signals(signum).name
    p.send_signal(signum)
    wait_for_line(out, f"{name}: stopping after this chunk")
    p.send_signal(signum)
    return name, p.communicate(timeout=DEADLINE_S)[1]


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signals_are_answered_inside_an_xla_call(signum, code):
    """The first signal is acknowledged while the program runs, the second exits at once."""
    p = subprocess.Popen([sys.executable, "-c", ENDLESS], env=ENV, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with killed_on_exit(p):
        out = lines_of(p.stdout)
        wait_for_line(out, "inside XLA")
        name, err = signal_twice(p, out, signum)
    one_line(err, p.returncode, code, f"{name} again: exited at once, nothing saved")


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc to see the handler")
@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143)])
def test_signals_inside_a_chunk_are_answered_there(tmp_path, signum, code):
    """The first signal is acknowledged while the chunk runs; the second exits at once (143 / 130),
    with the lock released and no checkpoint or metrics row written."""
    d = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "foda_jax.train", *LONG, "--run-dir", str(d)], env=ENV,
                         text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with killed_on_exit(p):
        out = lines_of(p.stdout)
        end = time.monotonic() + DEADLINE_S
        while not (p.poll() is None and caught(p.pid, signal.SIGTERM)):  # SIGINT: Python's own, from the start
            assert p.poll() is None and time.monotonic() < end, p.stderr.read()[-3000:]
            time.sleep(0.05)
        name, err = signal_twice(p, out, signum)
    one_line(err, p.returncode, code, f"{name} again: exited at once, nothing saved")
    assert not (d / "writer.lock").exists(), "the lock outlived its run"
    assert not [n for n in os.listdir(d / "checkpoints") if n.isdigit()], "a checkpoint was written"
    assert not (d / "metrics.csv").exists() or len((d / "metrics.csv").read_text().splitlines()) <= 1
