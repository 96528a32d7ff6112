"""``campaign run ENTRY``: one entry's programs end to end, writing as they go.

Each program is one ``foda-compare`` process (``python -m foda_jax.compare``)
under ``OUT/<entry>/p<k>/``; its long log ``<task>/metrics.csv`` and
``timing.csv`` grow chunk by chunk, so a machine taken back mid-way leaves
the curves so far (``campaign merge`` cuts per-run CSVs from them). Beside
them: ``OUT/<entry>/log.txt`` (every program's output), ``device.json``
(platform, device, versions, commit) and, at the end, ``run.json`` (each
program's exit code and wall time). ``--detach`` starts the same command in
a new process session and returns at once, so the job outlives the shell
that started it.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import List, Optional

from experiments.campaign import manifest


def commit() -> str:
    """``$FODA_COMMIT``, else the checkout's ``git rev-parse HEAD`` (+ "-dirty"), else "unknown"."""
    if os.environ.get("FODA_COMMIT"):
        return os.environ["FODA_COMMIT"]
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def device_info() -> dict:
    """What the entry ran on: JAX's platform and devices, versions, host and commit."""
    import platform

    import jax

    d = jax.devices()[0]
    return {"platform": d.platform, "device": getattr(d, "device_kind", str(d)), "devices": len(jax.devices()),
            "jax": jax.__version__, "python": platform.python_version(), "host_cpus": os.cpu_count(),
            "commit": commit()}


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def run_entry(name: str, out: str, max_minutes: Optional[float], programs: Optional[List[int]] = None) -> int:
    """Run ``name``'s programs (all, or the indices ``programs``) one after another under
    ``out/<name>/``; returns the worst exit code (0 all done, 75 stopped by ``max_minutes``)."""
    e = manifest.entry(name)
    root = os.path.join(out, name)
    os.makedirs(root, exist_ok=True)
    _write_json(os.path.join(root, "device.json"), device_info())
    deadline = None if max_minutes is None else time.time() + 60.0 * max_minutes
    record = {"entry": name, "programs": []}
    worst = 0
    with open(os.path.join(root, "log.txt"), "a") as log:
        for k, variants in enumerate(e.program_variants()):
            if programs is not None and k not in programs:
                continue
            left = None if deadline is None else max(0.5, (deadline - time.time()) / 60.0)
            argv = manifest.program_argv(e, variants, os.path.join(root, f"p{k}"), left)
            cmd = [sys.executable, "-m", manifest.program_module(variants), *argv]
            log.write(f"$ {' '.join(cmd)}\n")
            log.flush()
            t0 = time.time()
            rc = subprocess.call(cmd, stdout=log, stderr=subprocess.STDOUT)
            record["programs"].append({"program": k, "variants": [v.name for v in variants],
                                       "command": manifest.program_command(variants, argv),
                                       "rc": rc, "wall_s": round(time.time() - t0, 1)})
            _write_json(os.path.join(root, "run.json"), record)
            worst = max(worst, rc)
    return worst


def detach(argv: List[str], out: str, name: str) -> int:
    """Start ``python -m experiments.campaign run ...`` (without --detach) in a new process
    session; print its pid and log path."""
    os.makedirs(os.path.join(out, name), exist_ok=True)
    cmd = [sys.executable, "-m", "experiments.campaign", *[a for a in argv if a != "--detach"]]
    with open(os.path.join(out, name, "job.txt"), "a") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    print(f"started {name} (pid {proc.pid}); log: {os.path.join(out, name, 'log.txt')}")
    return 0
