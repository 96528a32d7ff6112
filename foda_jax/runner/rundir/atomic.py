"""Files that are never seen half-written: write a temporary file, fsync it, rename it over.

A reader (or a process killed mid-write) sees either the old content or the
new, never a prefix of the new. The temporary file sits next to the target
(``<name>.tmp<pid>``, same file system, so the rename is atomic) and is
removed if the write fails (disk full, file-size limit, ...).
"""
from __future__ import annotations

import json
import os
from typing import Union


def write_bytes(path: str, data: bytes) -> None:
    """Replace ``path`` with ``data`` atomically (the directory must exist).

    OSError (ENOSPC, EFBIG, EACCES, ...) propagates after the temporary file
    is removed; ``path`` is then unchanged.
    """
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
    sync_dir(os.path.dirname(os.path.abspath(path)))


def write_text(path: str, text: str) -> None:
    """Replace ``path`` with UTF-8 ``text`` atomically (see :func:`write_bytes`)."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str, obj: Union[dict, list], indent: int = 1) -> None:
    """Replace ``path`` with ``obj`` as JSON atomically; non-JSON values are written with ``str``."""
    write_text(path, json.dumps(obj, indent=indent, default=str) + "\n")


def read_json(path: str, error=None):
    """``path``'s JSON; a damaged file (truncated, not JSON, unreadable) raises ``error`` (default
    :class:`foda_jax.config.ConfigError`) in one line naming the file, never a bare JSON error."""
    from foda_jax.config import ConfigError

    try:
        with open(path) as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError, OSError) as e:
        reason = e.strerror if isinstance(e, OSError) and e.strerror else f"not JSON: {e}"
        raise (error or ConfigError)(f"{path} is damaged ({reason}); restore it or remove it") from None


def sync_dir(directory: str) -> None:
    """fsync a directory so a rename inside it survives a power cut (no-op where unsupported)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass
