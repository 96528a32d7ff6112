"""Flag value types whose errors name the flag and the expected form, on one line.

argparse turns an ``ArgumentTypeError`` raised by a ``type=`` function into
``argument --steps: expected an integer, got 'abc'``; :class:`OneLineParser`
prints that single line (``error: ...``) and exits 2 instead of the usage
block. Numbers must be finite (``inf`` / ``nan`` are refused), and comma
lists must be non-empty and free of duplicates (each entry is one run).
"""
from __future__ import annotations

import argparse
import math
import sys
from typing import List, Tuple


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line on stderr and exit code 2 (no usage block)."""

    def error(self, message: str):
        """Print ``error: <message> (see --help)`` and exit 2."""
        sys.stderr.write(f"error: {message} (see --help)\n")
        sys.exit(2)


def integer(text: str) -> int:
    """An integer flag value, e.g. ``--steps 2000``."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def number(text: str) -> float:
    """A finite number, e.g. ``--gamma 0.99`` (``inf`` and ``nan`` are refused)."""
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def nonnegative(text: str) -> float:
    """A finite number >= 0, e.g. ``--updates-per-step 0.5``."""
    x = number(text)
    if x < 0:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return x


def positive(text: str) -> float:
    """A finite number > 0, e.g. ``--actor-lr 3e-4``."""
    x = number(text)
    if x <= 0:
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return x


def positive_list(text: str) -> List[float]:
    """A comma list of distinct finite numbers > 0, e.g. ``--eta0 5,10`` (one run each)."""
    parts = [p.strip() for p in text.split(",")]
    if not text.strip() or any(not p for p in parts):
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers > 0 such as 5,10, got {text!r}")
    values = []
    for p in parts:
        try:
            values.append(positive(p))
        except argparse.ArgumentTypeError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated finite numbers > 0 such as 5,10, got {text!r}") from None
    twice = [v for i, v in enumerate(values) if v in values[:i]]
    if twice:
        raise argparse.ArgumentTypeError(f"lists {twice[0]:g} twice in {text!r} (each value is one run)")
    return values


def integer_list(text: str) -> Tuple[int, ...]:
    """A comma list of integers, e.g. ``--hidden 256,256``."""
    parts = [p.strip() for p in text.split(",")]
    try:
        if not text.strip() or any(not p for p in parts):
            raise ValueError
        return tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 256,256, got {text!r}") from None


def prog_name(module_form: str) -> str:
    """The name ``usage:`` shows: the console script run (``foda-train``), else ``module_form``
    (``python -m foda_jax.train``)."""
    import os
    import sys

    script = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return script if script.startswith("foda-") else module_form


def add_alias(parser: argparse.ArgumentParser, old: str, dest: str, type=None) -> None:
    """Accept ``old`` as a hidden second spelling of the option stored in ``dest``.

    Add it after the option itself: that one's default stands, ``--help``
    shows one name per idea, and a command written with ``old`` still runs.
    """
    parser.add_argument(old, dest=dest, type=type, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
