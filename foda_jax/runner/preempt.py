"""SIGTERM / SIGINT as a request to stop at the next chunk boundary.

Cluster schedulers send SIGTERM some time before they kill a job, and Ctrl-C
sends SIGINT. While a :class:`StopOnSignal` is active, the first of either
only records the request (and says so on stdout): the training loop
finishes the chunk it is in, writes a checkpoint (unless a recent one
exists) and stops with :class:`Stopped`. A second signal exits at once
(exit code 128 + signal number) after ``on_second`` (which releases the run
directory's lock); nothing is saved then.

Python runs its signal handlers only when the main thread executes
bytecode, which it does not while XLA compiles or runs a chunk. So the
handler proper runs on a watcher thread, woken through
:func:`signal.set_wakeup_fd` (the C-level handler writes the signal's
number there at once): it acknowledges the first signal and ends the
process on the second even in the middle of a chunk.
"""
from __future__ import annotations

import os
import signal
import socket
import threading
from typing import Callable, Optional

SIGNALS = (signal.SIGTERM, signal.SIGINT)
EXIT_CODES = {signal.SIGTERM: 143, signal.SIGINT: 130}  # 128 + signal number, as a shell reports it


class Stopped(Exception):
    """Training stopped on a signal after ``env_steps``; ``checkpoint``: the newest one's env step
    (None if none), ``saved``: whether it holds the state at ``env_steps``, ``age_s``: else its age;
    ``where``: what stopped, named before the message (a comparison's task), or None."""

    def __init__(self, signum: int, env_steps: int, checkpoint: Optional[int], saved: bool,
                 age_s: Optional[float] = None, where: Optional[str] = None):
        self.signum, self.env_steps, self.checkpoint, self.saved, self.age_s, self.where = (
            signum, env_steps, checkpoint, saved, age_s, where)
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
            age = "" if self.age_s is None else f", {self.age_s:.0f} s old"
            kept = (f"kept the recent checkpoint at env step {self.checkpoint}{age} (see --save-on-stop-after); "
                    f"the steps after it are redone")
        where = f"{self.where}: " if self.where else ""
        return f"{where}stopped by {name} after env step {self.env_steps}; {kept}; continue with --resume"


def stop(signum: int, ckpt, env_steps: int, state, save_after_s: float) -> Stopped:
    """Save ``state`` at ``env_steps`` through ``ckpt`` (a checkpoint Manager, or None) unless its
    newest checkpoint is at that step or younger than ``save_after_s``; the Stopped to raise."""
    latest = None if ckpt is None else ckpt.latest_step()
    age = None if latest is None else ckpt.age_s()
    if ckpt is not None and latest != env_steps and (latest is None or age is None or age >= save_after_s):
        ckpt.save(env_steps, state)
        latest = env_steps
    return Stopped(signum, env_steps, latest, latest == env_steps, age)


class StopOnSignal:
    """Context manager: SIGTERM/SIGINT set :attr:`signum` instead of killing the process.

    Only the main thread can install signal handlers; elsewhere it does
    nothing and the default behaviour stays. The signals are handled on a
    watcher thread (see the module doc), so :attr:`signum` is set, and the
    first signal acknowledged, while the main thread is still inside XLA. ``on_second`` runs before a
    second signal ends the process; ``save_after_s`` is what the loop passes
    to :func:`stop`.
    """

    def __init__(self, on_second: Callable[[], None] = lambda: None, save_after_s: float = 60.0):
        self.signum: Optional[int] = None
        self.on_second, self.save_after_s = on_second, save_after_s
        self._old = {}

    @property
    def requested(self) -> bool:
        """Whether a stop was asked for."""
        return self.signum is not None

    def check(self, ckpt, env_steps: int, state) -> None:
        """At a chunk boundary: raise :func:`stop`'s Stopped if a signal came, else nothing."""
        if self.signum is not None:
            raise stop(self.signum, ckpt, env_steps, state, self.save_after_s)

    def _handle(self, signum) -> None:
        """One signal, on the watcher thread: record and acknowledge it, or exit on the second."""
        name = signal.Signals(signum).name
        if self.signum is None:
            self.signum = signum  # the loop reports it on stderr, in one line, when it stops
            os.write(1, f"{name}: stopping after this chunk (send it again to exit at once, unsaved)\n".encode())
            return
        os.write(2, f"error: {name} again: exited at once, nothing saved\n".encode())
        try:
            self.on_second()
        finally:
            os._exit(EXIT_CODES.get(signum, 128 + int(signum)))

    def _watch(self, reader: socket.socket) -> None:
        """The watcher thread: each byte the C-level handler writes is one signal's number."""
        with reader:
            while True:
                try:
                    data = reader.recv(64)
                except OSError:
                    return
                if not data:
                    return
                for signum in data:
                    if signum in EXIT_CODES:
                        self._handle(signum)

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            reader, self._writer = socket.socketpair()
            self._writer.setblocking(False)
            self._old_fd = signal.set_wakeup_fd(self._writer.fileno(), warn_on_full_buffer=False)
            threading.Thread(target=self._watch, args=(reader,), name="stop-on-signal", daemon=True).start()
            for s in SIGNALS:  # a Python handler must be set for the wakeup byte; it does nothing itself
                self._old[s] = signal.signal(s, _ignore)
        return self

    def __exit__(self, *exc) -> None:
        for s, old in self._old.items():
            signal.signal(s, old)
        if self._old:
            signal.set_wakeup_fd(self._old_fd)
            self._writer.close()  # the watcher's recv returns b"": it ends
        self._old = {}


def _ignore(signum, frame) -> None:
    """The Python-level handler: the watcher thread handles the signal (:meth:`StopOnSignal._handle`)."""
