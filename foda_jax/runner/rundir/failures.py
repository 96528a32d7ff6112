"""Failures of the machine rather than of the input: a full disk, a file-size limit, memory.

:func:`classify` recognises them in whatever exception the failing layer
raised (Python's OSError, tensorstore's ValueError carrying
``os_error_code=...``, XLA's ``RESOURCE_EXHAUSTED``, MemoryError) and gives
the CLI's exit code with one line of text. Anything else is not classified.
"""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import shutil
import sys
import time
from typing import Optional, Tuple

EXIT_WRITE = 4  # could not write: disk full, file-size limit, quota, read-only or failing disk
EXIT_MEMORY = 5  # the machine could not give memory the run needed

WRITE_ERRNOS = {errno.ENOSPC: "no space left on device", errno.EFBIG: "file too large (file-size limit)",
                errno.EDQUOT: "disk quota exceeded", errno.EIO: "input/output error",
                errno.EROFS: "read-only file system"}
# How tensorstore (orbax's writer) and XLA spell these in their messages.
_OS_CODE = re.compile(r"os_error_code='?(\d+)")
_WRITE_TEXT = {"No space left on device": errno.ENOSPC, "File too large": errno.EFBIG,
               "Disk quota exceeded": errno.EDQUOT, "Read-only file system": errno.EROFS}
_MEMORY_TEXT = ("RESOURCE_EXHAUSTED", "Out of memory", "out of memory", "bad_alloc", "Cannot allocate memory",
                "Failed to allocate")
_TMP_MARK = ".orbax-checkpoint-tmp"


class MachineError(Exception):
    """A write or an allocation the machine refused; ``exit_code`` is EXIT_WRITE or EXIT_MEMORY."""

    def __init__(self, message: str, exit_code: int):
        super().__init__(message)
        self.exit_code = exit_code


def write_errno(e: BaseException) -> Optional[int]:
    """The errno of a failed write in ``e`` (or the exceptions it was raised from), else None."""
    for x in _chain(e):
        if isinstance(x, OSError) and x.errno in WRITE_ERRNOS:
            return x.errno
        text = str(x)
        m = _OS_CODE.search(text)
        if m and int(m.group(1)) in WRITE_ERRNOS:
            return int(m.group(1))
        for words, code in _WRITE_TEXT.items():
            if words in text:
                return code
    return None


def is_memory(e: BaseException) -> bool:
    """Whether ``e`` (or what it was raised from) says an allocation failed."""
    for x in _chain(e):
        if isinstance(x, MemoryError) or (isinstance(x, OSError) and x.errno == errno.ENOMEM):
            return True
        if any(words in str(x) for words in _MEMORY_TEXT):
            return True
    return False


def classify(e: BaseException, doing: str, checkpoint_dir: Optional[str] = None) -> Optional[MachineError]:
    """A one-line MachineError for a failed write or allocation while ``doing`` (e.g. 'saving
    checkpoint 400 in runs/x'), or None if ``e`` is neither. ``checkpoint_dir``: the run's
    checkpoints folder; a write failure before its first checkpoint says so (a --resume then
    starts the run again from env step 0) instead of promising earlier checkpoints."""
    code = write_errno(e)
    if code is not None:
        if checkpoint_dir is not None and not has_finished_checkpoint(checkpoint_dir):
            return MachineError(f"{doing}: {WRITE_ERRNOS[code]} (errno {code}); no checkpoint was saved yet: "
                                f"free space or raise the limit, then --resume starts the run again from "
                                f"env step 0", EXIT_WRITE)
        return MachineError(f"{doing}: {WRITE_ERRNOS[code]} (errno {code}); earlier checkpoints are intact: "
                            f"free space or raise the limit, then continue with --resume", EXIT_WRITE)
    if is_memory(e):
        first = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        return MachineError(f"{doing}: out of memory ({first}); the memory check counts only the replay "
                            f"buffers: use fewer --num-seeds or a smaller --buffer-size", EXIT_MEMORY)
    return None


def has_finished_checkpoint(checkpoint_dir: str) -> bool:
    """Whether ``checkpoint_dir`` holds a finished checkpoint (a step's folder, not a save's temporary one)."""
    try:
        return any(n.isdigit() for n in os.listdir(checkpoint_dir))
    except OSError:
        return False


def hide_closed_loop_callbacks() -> None:
    """From now on, drop the "Event loop is closed" RuntimeErrors that sys.unraisablehook gets
    (every other unraisable exception still reaches the hook there was). A failed orbax read
    leaves tensorstore callbacks that fire on its closed asyncio loop, during the read and
    after it, each printing a traceback around the one line that reports the failure; the
    checkpoint readers call this before they read. Idempotent."""
    before = sys.unraisablehook
    if getattr(before, "hides_closed_loop", False):
        return

    def hook(unraisable):
        e = unraisable.exc_value
        if not (isinstance(e, RuntimeError) and str(e) == "Event loop is closed"):
            before(unraisable)
    hook.hides_closed_loop = True
    sys.unraisablehook = hook


@contextlib.contextmanager
def background_errors_hidden():
    """Hide exceptions raised in background threads' callbacks (``sys.unraisablehook``) while the
    block runs, and for good if it fails. A failed orbax save makes its writer threads report the
    same failure hundreds of times into a closed event loop, and its abandoned asyncio tasks log
    "Task exception was never retrieved" whenever they are garbage-collected; the process reports
    the failure once, then exits, so on failure asyncio's log records are hidden for good too."""
    before = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        yield
    except BaseException:
        logging.getLogger("asyncio").setLevel(logging.CRITICAL + 1)  # the quiet hook stays too
        raise
    sys.unraisablehook = before


def remove_unfinished_saves(checkpoint_dir: str, settle_s: float = 0.5, timeout_s: float = 10.0) -> list:
    """Delete orbax's temporary ``<step>.orbax-checkpoint-tmp*`` directories (a failed save's
    leftovers; never a finished checkpoint); returns the names removed.

    The writer threads of a failed save may still create files for a moment,
    so this repeats until no temporary directory has appeared for ``settle_s``
    (at most ``timeout_s``).
    """
    removed, deadline, quiet_since = set(), time.time() + timeout_s, time.time()
    while time.time() < deadline and time.time() - quiet_since < settle_s:
        try:
            names = [n for n in os.listdir(checkpoint_dir) if _TMP_MARK in n]
        except OSError:
            break
        for n in names:
            shutil.rmtree(os.path.join(checkpoint_dir, n), ignore_errors=True)
        if names:
            removed.update(names)
            quiet_since = time.time()
        time.sleep(0.05)
    return sorted(removed)


def _chain(e: BaseException):
    """``e`` and the exceptions it was raised from or during (causes, contexts), once each."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__
