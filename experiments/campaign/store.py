"""Where a campaign entry's results live, and ``campaign merge``: a job's output into them.

An entry's folder ``RESULTS/<entry>/`` holds, per program k, ``p<k>/<task>/``
with one gzipped CSV per run (``<variant>_seed<s>.csv.gz``, the rows of
``foda_jax.runner.rundir.taskdir.export_runs``), ``timing.csv``, and the program's
``summary.json`` / ``task.json`` where it wrote them; beside
them the job's ``log.txt``, ``device.json`` and ``run.json``. Nothing else
(no checkpoints, TensorBoard events, policy exports or long ``metrics.csv``,
which the per-run CSVs repeat).
"""
from __future__ import annotations

import glob
import gzip
import os
import shutil
import tempfile
from typing import List

from experiments.campaign import manifest

RESULTS = os.path.join("docs", "results", "campaign")
KEPT = ("timing.csv", "summary.json", "task.json")
JOB_FILES = ("log.txt", "device.json", "run.json")


def entry_dir(results: str, name: str) -> str:
    """``results/<name>``."""
    return os.path.join(results, name)


def run_files(results: str, e: manifest.Entry) -> List[str]:
    """The per-run CSVs (gzipped or not) merged for ``e``, sorted."""
    pattern = os.path.join(entry_dir(results, e.name), "p*", e.task, "*_seed*.csv*")
    return sorted(glob.glob(pattern))


def load_entry(results: str, e: manifest.Entry):
    """Every merged run of ``e`` as one DataFrame (columns of ``export_runs``, plus ``stem``:
    the :class:`~experiments.campaign.manifest.Variant` name from the file name), or None."""
    import pandas as pd

    frames = []
    for f in run_files(results, e):
        df = pd.read_csv(f)
        df["stem"] = stem_variant(os.path.basename(f))
        frames.append(df)
    return pd.concat(frames, ignore_index=True) if frames else None


def stem_variant(filename: str) -> str:
    """The variant of a per-run file name: ``foda_eta0-5_seed3.csv.gz`` -> ``foda_eta0-5``."""
    return filename.split(".csv")[0].rsplit("_seed", 1)[0]


def merge(src: str, name: str, results: str = RESULTS) -> List[str]:
    """Copy ``src`` (a ``campaign run`` folder ``OUT/<name>``, with ``p<k>/<task>/``) into
    ``results/<name>``: per-run CSVs cut from each program's ``metrics.csv`` (so a job
    stopped or taken back mid-way still gives the curves so far) and gzipped, plus
    :data:`KEPT` and :data:`JOB_FILES`. Returns the files written."""
    from foda_jax.runner.rundir.taskdir import export_runs

    e = manifest.entry(name)
    programs = sorted(glob.glob(os.path.join(src, "p*", e.task)))
    if not programs:
        raise FileNotFoundError(f"{src}: no p<k>/{e.task}/ folder of a campaign run of {name}")
    dest_root = entry_dir(results, name)
    written = []
    for task_dir in programs:
        program = os.path.basename(os.path.dirname(task_dir))
        dest = os.path.join(dest_root, program, e.task)
        os.makedirs(dest, exist_ok=True)
        with tempfile.TemporaryDirectory() as tmp:  # the source folder is left as it is
            if os.path.exists(os.path.join(task_dir, "metrics.csv")):
                shutil.copyfile(os.path.join(task_dir, "metrics.csv"), os.path.join(tmp, "metrics.csv"))
            paths = export_runs(tmp, e.task) or sorted(glob.glob(os.path.join(task_dir, "*_seed*.csv")))
            for path in paths:
                out = os.path.join(dest, os.path.basename(path) + ".gz")
                with open(path, "rb") as fi, gzip.GzipFile(out, "wb", mtime=0) as fo:
                    shutil.copyfileobj(fi, fo)
                written.append(out)
        written += _copy(task_dir, dest, KEPT)
    written += _copy(src, dest_root, JOB_FILES)
    return written


def _copy(src: str, dest: str, names) -> List[str]:
    out = []
    for n in names:
        if os.path.exists(os.path.join(src, n)):
            shutil.copyfile(os.path.join(src, n), os.path.join(dest, n))
            out.append(os.path.join(dest, n))
    return out
