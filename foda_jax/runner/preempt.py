"""SIGTERM / SIGINT as a request to stop at the next chunk boundary.

Cluster schedulers send SIGTERM some time before they kill a job, and Ctrl-C
sends SIGINT. While a :class:`StopOnSignal` is active, the first of either
only records the request: the training loop finishes the chunk it is in,
writes a checkpoint (unless a recent one exists) and stops. A second signal
exits at once (exit code 128 + signal number) after ``on_second`` (which
releases the run directory's lock); nothing is saved then.
"""
from __future__ import annotations

import os
import signal
import threading
from typing import Callable, Optional

SIGNALS = (signal.SIGTERM, signal.SIGINT)
EXIT_CODES = {signal.SIGTERM: 143, signal.SIGINT: 130}  # 128 + signal number, as a shell reports it


class Stopped(Exception):
    """Training stopped on a signal; ``signum`` and the newest checkpoint's env step (None if none)."""

    def __init__(self, signum: int, env_steps: int, checkpoint: Optional[int], saved: bool):
        self.signum, self.env_steps, self.checkpoint, self.saved = signum, env_steps, checkpoint, saved
        super().__init__(self.message())

    @property
    def exit_code(self) -> int:
        """130 for SIGINT, 143 for SIGTERM (128 + the signal's number)."""
        return 128 + int(self.signum)

    def message(self) -> str:
        """One line: which signal, where training stopped, what was saved."""
        name = signal.Signals(self.signum).name
        if self.checkpoint is None:
            kept = "no checkpoint yet (--resume restarts the run from env step 0)"
        elif self.saved:
            kept = f"saved a checkpoint at env step {self.checkpoint}"
        else:
            kept = f"the newest checkpoint (env step {self.checkpoint}) is recent, none saved"
        return f"stopped by {name} after env step {self.env_steps}; {kept}; continue with --resume"


class StopOnSignal:
    """Context manager: SIGTERM/SIGINT set :attr:`signum` instead of killing the process.

    Only the main thread can install signal handlers; elsewhere it does
    nothing and the default behaviour stays. ``on_second`` runs before a
    second signal ends the process.
    """

    def __init__(self, on_second: Callable[[], None] = lambda: None):
        self.signum: Optional[int] = None
        self.on_second = on_second
        self._old = {}

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self.signum is not None

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum  # the loop reports it, in one line, when it stops
            return
        # os.write, not print: the handler may interrupt a print in progress
        os.write(2, f"error: {signal.Signals(signum).name} again: exited at once, nothing saved\n".encode())
        try:
            self.on_second()
        finally:
            os._exit(EXIT_CODES.get(signum, 128 + int(signum)))

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._old[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old = {}
