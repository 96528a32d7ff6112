"""``foda_jax.__version__``: the installed distribution's version, else ``pyproject.toml``'s."""
from __future__ import annotations

import importlib.metadata
import os
import re

DISTRIBUTION = "foda_jax"


def pyproject_version(path: str) -> str | None:
    """The ``version = "..."`` a ``pyproject.toml`` states, or None (no file, no such line)."""
    try:
        with open(path) as f:
            found = re.search(r'^version\s*=\s*"([^"]+)"', f.read(), re.MULTILINE)
    except OSError:
        return None
    return found.group(1) if found else None


def package_version() -> str:
    """The version of the installed ``foda_jax`` distribution; in a source tree that is not
    installed, the version its ``pyproject.toml`` states; "unknown" if neither is found."""
    try:
        return importlib.metadata.version(DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError:
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        return pyproject_version(os.path.join(root, "pyproject.toml")) or "unknown"


__version__ = package_version()
