"""``run_info.json``: what produced a run directory, for reproducing it later.

Recorded once when a run starts: the program's config (its ``method`` the
first run's, its ``learners`` the union it compiles), the run labels, each
run's own record (``runs``, :func:`foda_jax.runner.report.records.run_record`),
foda_jax's version, package versions, the jax devices, the git commit of the
source tree and whether its tracked files had uncommitted changes, the
command line and the start time. Each ``--resume`` appends an entry to
``resumes`` (command line, time, the checkpoint it continued from, versions,
devices, commit), so a run continued on another machine or version says so.
A comparison's results folder gets the same provenance without a config
(:func:`record_provenance`; later calls into it are appended to ``later_calls``).

Also home of :func:`device_memory_bytes`, the memory the input validation
compares the replay buffers against.
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
import time
from typing import Dict, List, Optional, Tuple

from foda_jax.config import config_dict  # noqa: F401  (the runner's callers use it from here)
from foda_jax.runner.rundir import atomic

FILENAME = "run_info.json"
# Distribution names whose versions are recorded (absent ones are skipped).
PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "chex", "numpy", "brax",
            "mujoco", "mujoco-mjx", "playground", "metaworld")


def package_versions(names=PACKAGES) -> Dict[str, str]:
    """Installed versions of ``names`` (from package metadata; nothing is imported)."""
    out = {}
    for n in names:
        try:
            out[n] = importlib.metadata.version(n)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def jax_devices() -> List[str]:
    """One line per jax device: platform, kind and id."""
    import jax

    return [f"{d.platform}:{d.id} {getattr(d, 'device_kind', '')}".strip() for d in jax.devices()]


def git_commit(start: Optional[str] = None) -> Optional[str]:
    """The commit checked out in the git work tree holding ``start`` (default: this package).

    Reads ``.git`` directly (HEAD, loose refs, packed-refs; ``.git`` files of
    worktrees), so it needs no git binary; None outside a repository.
    """
    d = os.path.abspath(start or os.path.dirname(__file__))
    while True:
        git = os.path.join(d, ".git")
        if os.path.exists(git):
            try:
                return _read_head(_git_dir(git))
            except OSError:
                return None
        parent = os.path.dirname(d)
        if parent == d:
            return None
        d = parent


def _git_dir(git: str) -> str:
    if os.path.isdir(git):
        return git
    with open(git) as f:  # a worktree's ".git" file: "gitdir: <path>"
        line = f.read().strip()
    path = line.split(":", 1)[1].strip()
    return path if os.path.isabs(path) else os.path.join(os.path.dirname(git), path)


def _read_head(gitdir: str) -> Optional[str]:
    with open(os.path.join(gitdir, "HEAD")) as f:
        head = f.read().strip()
    if not head.startswith("ref:"):
        return head or None  # detached HEAD
    ref = head.split(":", 1)[1].strip()
    common = gitdir
    if os.path.exists(os.path.join(gitdir, "commondir")):  # linked worktree
        with open(os.path.join(gitdir, "commondir")) as f:
            common = os.path.join(gitdir, f.read().strip())
    for base in (gitdir, common):
        p = os.path.join(base, ref)
        if os.path.exists(p):
            with open(p) as f:
                return f.read().strip() or None
    packed = os.path.join(common, "packed-refs")
    if os.path.exists(packed):
        with open(packed) as f:
            for line in f:
                parts = line.split()
                if len(parts) == 2 and parts[1] == ref:
                    return parts[0]
    return None


def git_dirty(start: Optional[str] = None) -> Optional[bool]:
    """Whether the git work tree holding ``start`` (default: this package) has uncommitted changes
    to tracked files (``git status --porcelain --untracked-files=no``); None without git or a repository."""
    d = os.path.abspath(start or os.path.dirname(__file__))
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=d,
                             capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def environment(argv: Optional[List[str]] = None) -> dict:
    """Versions (foda_jax's and its packages'), devices, commit and dirty flag, command line, the time."""
    from foda_jax._version import __version__

    return {"argv": list(sys.argv if argv is None else argv),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "foda_jax": __version__,
            "python": sys.version.split()[0],
            "packages": package_versions(),
            "devices": jax_devices(),
            "git_commit": git_commit(),
            "git_dirty": git_dirty()}


def write(run_dir: str, cfg, labels, argv: Optional[List[str]] = None, **extra) -> dict:
    """Write ``run_dir/run_info.json`` for a fresh run; returns what was written."""
    from foda_jax.runner.report.records import run_records

    info = {"config": config_dict(cfg), "labels": labels, "runs": run_records(cfg, labels),
            **environment(argv), **extra, "resumes": []}
    atomic.write_json(os.path.join(run_dir, FILENAME), info)
    return info


def record_provenance(run_dir: str, argv: Optional[List[str]] = None, **extra) -> dict:
    """Add this call's :func:`environment` to ``run_dir/run_info.json``: the first call writes it,
    every later one (a ``--resume``, another suite into the same folder) appends to ``later_calls``.

    For a comparison's results folder, whose tasks record their own configs and runs. An
    unreadable file is kept aside as ``run_info.json.damaged-<time>`` and started afresh.
    Returns what was written.
    """
    os.makedirs(run_dir, exist_ok=True)
    path = os.path.join(run_dir, FILENAME)
    entry = {**environment(argv), **extra}
    info = None
    if os.path.exists(path):
        try:
            with open(path) as f:
                info = json.load(f)
        except (OSError, ValueError):
            os.replace(path, f"{path}.damaged-{time.strftime('%Y%m%d-%H%M%S')}")
    if isinstance(info, dict):
        info.setdefault("later_calls", []).append(entry)
    else:
        info = {**entry, "later_calls": []}
    atomic.write_json(path, info)
    return info


def record_resume(run_dir: str, from_step: int, argv: Optional[List[str]] = None, **extra) -> None:
    """Append a resume entry to ``run_info.json``.

    The file must be readable (OSError / ValueError otherwise: a damaged one
    is repaired first, :mod:`foda_jax.runner.rundir.repair`); it is replaced
    atomically, so a kill leaves the old or the new file, never a part.
    """
    path = os.path.join(run_dir, FILENAME)
    with open(path) as f:
        info = json.load(f)
    info.setdefault("resumes", []).append({"from_env_step": from_step, **environment(argv), **extra})
    atomic.write_json(path, info)


def device_memory_bytes() -> Tuple[Optional[int], str]:
    """(bytes, where) the first jax device can hold: its allocator limit, else physical RAM.

    GPUs report ``memory_stats()['bytes_limit']``; the CPU backend reports
    nothing, so the host's physical memory (``os.sysconf``) is used. (None,
    reason) if neither is known.
    """
    import jax

    dev = jax.devices()[0]
    try:
        stats = dev.memory_stats() or {}
    except Exception:  # some backends raise instead of returning None
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"device {dev.platform}:{dev.id} ({getattr(dev, 'device_kind', '')})"
    try:
        ram = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        return int(ram), "host RAM"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def human_bytes(n: float) -> str:
    """``1.5 GB``-style size (powers of 1000)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.1f} PB"
