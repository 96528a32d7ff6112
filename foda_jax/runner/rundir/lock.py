"""One writer per run directory: ``RUN_DIR/writer.lock``.

The lock file is created with ``O_CREAT | O_EXCL`` (exactly one process can
create it) and holds JSON naming its owner: pid, host name, boot id, the
process's start time (so a reused pid is not mistaken for the owner), the
time the lock was taken and the command line. It is removed when the owner
releases it (at exit, also after an error or a signal).

A lock left by a process that no longer runs on this host (killed with
``kill -9``, or the machine rebooted) is stale: :func:`acquire` takes it over
and says so in a one-line note. A lock of another host cannot be checked from
here, so it is refused with the owner's details and how to clear it.
"""
from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
from typing import Callable, Optional

FILENAME = "writer.lock"


class LockError(Exception):
    """The run directory is (or may be) written by another process; one line."""


def path_of(run_dir: str) -> str:
    """``RUN_DIR/writer.lock``."""
    return os.path.join(run_dir, FILENAME)


def boot_id() -> str:
    """This boot's id (Linux ``/proc/sys/kernel/random/boot_id``), else ''."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return ""


def process_start(pid: int) -> Optional[int]:
    """Start time of process ``pid`` in clock ticks since boot (Linux ``/proc``), None if unknown."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    try:  # field 22; the command name (field 2) may hold spaces, so split after its ')'
        return int(stat.rsplit(")", 1)[1].split()[19])
    except (IndexError, ValueError):
        return None


def owner_record(argv=None) -> dict:
    """What this process writes into the lock file."""
    pid = os.getpid()
    return {"pid": pid, "host": socket.gethostname(), "boot_id": boot_id(), "process_start": process_start(pid),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": list(sys.argv if argv is None else argv)}


def is_alive(owner: dict) -> Optional[bool]:
    """Whether the lock's owner still runs: True/False on this host, None for another host."""
    if owner.get("host") != socket.gethostname():
        return None
    if owner.get("boot_id") and owner.get("boot_id") != boot_id():
        return False  # this host rebooted since
    pid = owner.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # exists, owned by another user
    start = process_start(pid)
    return owner.get("process_start") is None or start is None or start == owner["process_start"]


def describe(owner: dict) -> str:
    """``pid 123 on host h since <time> (<command>)`` for messages."""
    cmd = " ".join(str(a) for a in owner.get("argv") or [])[:120]
    return (f"pid {owner.get('pid')} on host {owner.get('host')} since {owner.get('time')}"
            + (f" ({cmd})" if cmd else ""))


class RunLock:
    """The held lock of one run directory; :meth:`release` (or ``with``) removes it."""

    def __init__(self, run_dir: str, record: dict):
        self.run_dir, self.path, self.record = run_dir, path_of(run_dir), record

    def release(self) -> None:
        """Remove the lock file if it is still this process's (idempotent)."""
        if self.record is None:
            return
        try:
            if _read(self.path) == self.record:
                os.remove(self.path)
        except (OSError, ValueError):
            pass
        self.record = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def refuse_if_held(run_dir: str) -> None:
    """LockError (one line) if another live process holds ``run_dir``'s lock; reads only."""
    path = path_of(run_dir)
    if not os.path.exists(path):
        return
    owner = _read_settled(path)
    mine = isinstance(owner, dict) and owner.get("pid") == os.getpid() and owner.get("host") == socket.gethostname()
    if isinstance(owner, dict) and not mine and is_alive(owner):
        raise LockError(f"{run_dir} is being written by {describe(owner)}; one writer per run "
                        f"directory: wait for it to finish or stop it")


def acquire(run_dir: str, argv=None, note: Callable[[str], None] = lambda s: print(s, file=sys.stderr)) -> RunLock:
    """Take ``RUN_DIR/writer.lock`` (the directory must exist) or raise LockError (one line).

    A stale lock (owner gone from this host) is taken over, with ``note``
    told so; a live owner, another host's lock, or an unreadable lock file
    is refused. OSError (an unwritable directory, ...) propagates.
    """
    path = path_of(run_dir)
    record = owner_record(argv)
    for _ in range(20):  # a few rounds of: create, else inspect the existing lock
        if _create(path, record):
            return RunLock(run_dir, record)
        owner = _read_settled(path)
        if owner is None:
            continue  # released meanwhile
        alive = is_alive(owner) if isinstance(owner, dict) else None
        if alive:
            raise LockError(f"{run_dir} is being written by {describe(owner)}; one writer per run "
                            f"directory: wait for it to finish or stop it")
        if alive is None:
            who = describe(owner) if isinstance(owner, dict) else "an unreadable lock file"
            raise LockError(f"{run_dir} is locked by {who}, which cannot be checked from here; if no "
                            f"process writes that directory any more, delete {path} and try again")
        if _take_over(path, owner):
            note(f"note: {run_dir}: took over the stale lock of {describe(owner)}, which no longer runs")
    raise LockError(f"{run_dir}: could not take {path} (other processes keep taking it)")


def _create(path: str, record: dict) -> bool:
    """Create the lock file holding ``record``; False if it exists."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, json.dumps(record).encode())
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        os.remove(path)
        raise
    os.close(fd)
    return True


def _read(path: str):
    """The lock file's JSON (ValueError if it is not JSON, FileNotFoundError if absent)."""
    with open(path) as f:
        return json.loads(f.read())


def _read_settled(path: str, wait_s: float = 1.0):
    """The lock's owner record; None if the file vanished; the string 'unreadable' if it stays unparsable.

    A lock file is written right after it is created, so an empty or partial
    one is re-read for up to ``wait_s`` before it is called unreadable.
    """
    deadline = time.time() + wait_s
    while True:
        try:
            return _read(path)
        except FileNotFoundError:
            return None
        except (ValueError, OSError):
            if time.time() > deadline:
                return "unreadable"
            time.sleep(0.05)


def _take_over(path: str, stale: dict) -> bool:
    """Remove the stale lock ``stale`` (only if the file still holds it); whether it was removed.

    The file is first renamed to a name of this process, so of several
    processes taking over at once one removes it; a process that moved a
    fresh lock instead (another taker won meanwhile) links it back.
    """
    aside = f"{path}.stale{os.getpid()}"
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return False
    try:
        moved = _read(aside)
    except (OSError, ValueError):
        moved = None
    if moved == stale:
        os.remove(aside)
        return True
    try:
        os.link(aside, path)  # put the other process's lock back (fails if one exists again)
    except OSError as e:
        if e.errno != errno.EEXIST:
            raise
    os.remove(aside)
    return False
