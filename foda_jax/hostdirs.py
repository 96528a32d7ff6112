"""A multi-host run directory read as one run: its ``hostI-of-H/`` folders, in host order.

A launch over H processes (``JAX_NUM_PROCESSES=H``, docs/scaling.md) gives
process I the runs ``I*R/H .. (I+1)*R/H - 1`` of the program and its own
complete run directory ``RUN_DIR/hostI-of-H/``
(:func:`foda_jax.runner.sharding.host_run_dir`). Read in host order, the
folders' runs are the program's R runs: run ``g`` of the whole program is
run ``g - I*R/H`` of host I (:func:`locate`). :func:`foda_jax.load_policy`,
``foda-evaluate``, ``foda-plot`` and the statistics read ``RUN_DIR`` this way.
"""
from __future__ import annotations

import os
import re
from typing import List, Sequence, Tuple

from foda_jax.config import ConfigError

HOST_DIR = re.compile(r"host(\d+)-of-(\d+)")


class HostDirError(ConfigError):
    """The ``hostI-of-H/`` folders do not make one whole run; one line, CLI exit 2."""


def host_dirs(run_dir: str) -> List[str]:
    """The ``hostI-of-H/`` folders of ``run_dir``, host 0 first; [] if it has none.

    Raises HostDirError (one line) if they are not one whole launch: folders
    of launches over different host counts, or a host's folder missing.
    """
    try:
        entries = sorted(os.listdir(run_dir))
    except OSError:
        return []
    found = {}
    for name in entries:
        m = HOST_DIR.fullmatch(name)
        if m and os.path.isdir(os.path.join(run_dir, name)):
            found[int(m.group(1)), int(m.group(2))] = os.path.join(run_dir, name)
    if not found:
        return []
    counts = sorted({count for _, count in found})
    if len(counts) > 1:
        raise HostDirError(f"{run_dir} holds the folders of launches over {' and '.join(map(str, counts))} hosts "
                           f"(hostI-of-H/); keep one launch's folders")
    count = counts[0]
    missing = [f"host{i}-of-{count}/" for i in range(count) if (i, count) not in found]
    if missing:
        raise HostDirError(f"{run_dir} is a {count}-host run without {', '.join(missing)}; "
                           f"copy every host's folder into it")
    return [found[i, count] for i in range(count)]


def locate(runs_per_host: Sequence[int], g: int) -> Tuple[int, int]:
    """(host, run index within that host) of run ``g`` of the whole program, the hosts holding
    ``runs_per_host`` runs each in host order."""
    start = 0
    for host, n in enumerate(runs_per_host):
        if g < start + n:
            return host, g - start
        start += n
    raise IndexError(f"run {g} is past the {start} runs of the hosts")
