"""XLA's persistent compilation cache for the CLI and the experiments.

A GPU run spends about a minute compiling its training chunk and half a
minute its evaluation (docs/performance.md); a resumed run, a rerun or the
next task of a comparison with the same shapes then finds the compiled
programs on disk instead. JAX keys every entry by the program, the
compile options, the backend and the jax/jaxlib versions, so a stale entry
is never used; results do not change.
"""
from __future__ import annotations

import os
import warnings
from typing import Optional

OFF = ("off", "none", "")


def default_dir() -> str:
    """``$JAX_COMPILATION_CACHE_DIR`` if set, else ``~/.cache/foda_jax/xla``."""
    return os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "foda_jax", "xla")


def enable(path: Optional[str]) -> Optional[str]:
    """Point JAX's persistent cache at ``path`` (None: the default; 'off': disable).

    Returns the directory used, or None when disabled. Raises ValueError
    (one line) if the directory cannot be created.
    """
    import jax

    if path is not None and path.strip().lower() in OFF:
        return None
    path = os.path.abspath(os.path.expanduser(path or default_dir()))
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--compile-cache {path}: cannot create it ({e.strerror})") from None
    jax.config.update("jax_compilation_cache_dir", path)
    # An entry that cannot be written (disk full, file-size limit) or read back (a failed or
    # interrupted write can leave it truncated) costs one compile, after which the entry is written
    # again; the run reports failures to write its own files itself, so JAX's multi-line warnings
    # are left out.
    warnings.filterwarnings("ignore", message="Error writing persistent compilation cache entry")
    warnings.filterwarnings("ignore", message="Error reading persistent compilation cache entry")
    return path
