"""foda_jax.runner.rundir.failures and .preempt: machine failures and signals as exit codes."""
from __future__ import annotations

import errno
import os
import signal
import time

import pytest

from foda_jax.runner import preempt
from foda_jax.runner.rundir import failures


@pytest.mark.parametrize("exc, code", [
    (OSError(errno.ENOSPC, "No space left on device"), failures.EXIT_WRITE),
    (ValueError("OUT_OF_RANGE: Failed writing: ... File too large [os_error_code='27']"), failures.EXIT_WRITE),
    (RuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 123 bytes"), failures.EXIT_MEMORY),
    (MemoryError(), failures.EXIT_MEMORY),
])
def test_classify(exc, code):
    err = failures.classify(exc, "saving checkpoint 400 in d")
    assert err.exit_code == code and "\n" not in str(err) and str(err).startswith("saving checkpoint 400 in d: ")


def test_classify_follows_the_cause_and_ignores_others():
    try:
        try:
            raise OSError(errno.EFBIG, "File too large")
        except OSError as inner:
            raise RuntimeError("wrapped") from inner
    except RuntimeError as e:
        assert failures.classify(e, "x").exit_code == failures.EXIT_WRITE
    assert failures.classify(ValueError("bad value"), "x") is None
    assert failures.classify(OSError(errno.ENOENT, "missing"), "x") is None


def test_remove_unfinished_saves(tmp_path):
    (tmp_path / "200").mkdir()
    (tmp_path / "400.orbax-checkpoint-tmp-7").mkdir()
    (tmp_path / "400.orbax-checkpoint-tmp-7" / "f").write_text("x")
    assert failures.remove_unfinished_saves(str(tmp_path), settle_s=0.1) == ["400.orbax-checkpoint-tmp-7"]
    assert os.listdir(tmp_path) == ["200"]


def test_first_signal_is_recorded_and_handlers_restored():
    before = signal.getsignal(signal.SIGTERM)
    with preempt.StopOnSignal() as stop:
        assert not stop.requested
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(500):  # the watcher thread records it
            if stop.requested:
                break
            time.sleep(0.01)
        assert stop.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before
    msg = preempt.Stopped(signal.SIGTERM, 600, 600, True)
    assert msg.exit_code == 143 and "saved a checkpoint at env step 600" in str(msg)
    assert preempt.Stopped(signal.SIGINT, 300, None, False).exit_code == 130
