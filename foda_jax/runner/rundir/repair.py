"""Repairs a resume makes to a run directory, each losing nothing and said in one line.

* :func:`check_run_info` / :func:`rebuild_run_info`: a missing or
  half-written ``run_info.json`` is rebuilt from the checkpoint's metadata
  (config, labels and each run's record, options, command line); the damaged file is kept as
  ``run_info.json.damaged-<time>``.
* :func:`summary_from_metrics`: the ``summary.json`` of a complete run
  killed before writing it, from the final rows of ``metrics.csv``.
* :func:`set_aside`: the files of a run killed before its first checkpoint
  are moved to ``discarded/<time>/`` so the run can start again from env
  step 0.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import time
from typing import List, Optional

from foda_jax.runner.rundir import atomic
from foda_jax.runner.report.records import run_records

RUN_INFO, SUMMARY, METRICS, DISCARDED = "run_info.json", "summary.json", "metrics.csv", "discarded"
KEEP_IN_PLACE = ("writer.lock", DISCARDED)  # never moved by set_aside


def stamp() -> str:
    """A time stamp for names of set-aside files (local time, to the second)."""
    return time.strftime("%Y%m%d-%H%M%S")


def check_run_info(run_dir: str) -> Optional[str]:
    """None if ``run_info.json`` is a readable JSON object with a config, else what is wrong."""
    path = os.path.join(run_dir, RUN_INFO)
    if not os.path.exists(path):
        return "is missing"
    try:
        with open(path) as f:
            info = json.load(f)
    except (OSError, ValueError) as e:
        return f"is unreadable ({type(e).__name__}: {str(e)[:80]})"
    if not isinstance(info, dict) or "config" not in info:
        return "holds no config"
    return None


def rebuild_run_info(run_dir: str, meta: dict, step: int, problem: str) -> str:
    """Rebuild ``run_info.json`` from checkpoint ``step``'s metadata; returns the one-line note.

    What only the original file knew (start time, versions and devices of
    the first process) is lost; what made the run (config, labels, options,
    command line) comes back. The damaged file, if any, is kept aside.
    """
    path = os.path.join(run_dir, RUN_INFO)
    kept = ""
    if os.path.exists(path):
        aside = f"{path}.damaged-{stamp()}"
        os.replace(path, aside)
        kept = f"; the damaged file is kept as {os.path.basename(aside)}"
    argv = meta.get("argv")
    info = {"config": meta["config"], "labels": meta["labels"], "runs": run_records(meta["config"], meta["labels"]),
            "options": meta.get("options"), **({"layout": meta["layout"]} if "layout" in meta else {}),
            "argv": None if argv is None else ["python -m foda_jax.train", *argv],
            "rebuilt_from_checkpoint": int(step), "rebuilt_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "resumes": []}
    atomic.write_json(path, info)
    return (f"note: {path} {problem}; rebuilt it from checkpoint {step} (config, labels, options, command "
            f"line; the first start's time and versions are lost){kept}")


def summary_from_metrics(run_dir: str, labels: List[dict], env_steps: int) -> dict:
    """summary.json's content for a complete run, from metrics.csv's rows at ``env_steps``.

    ``final_eval`` holds each run's eval_return at that step (the final
    chunk always evaluates); the timings of the process that trained are
    unknown (None). KeyError / ValueError if metrics.csv lacks those rows.
    """
    final = {}
    with open(os.path.join(run_dir, METRICS), newline="") as f:
        for row in csv.DictReader(f):
            if int(row["env_steps"]) == env_steps:
                final[int(row["run"])] = float(row["eval_return"])
    if sorted(final) != list(range(len(labels))):
        raise ValueError(f"metrics.csv has no eval row at env step {env_steps} for every run")
    return {"labels": labels, "final_eval": [final[r] for r in range(len(labels))], "wall_s": None,
            "env_steps_per_s": None, "steady_env_steps_per_s": None, "written_by": "a resume of the complete run"}


def write_summary(run_dir: str, summary: dict) -> None:
    """Write ``summary.json`` atomically."""
    atomic.write_json(os.path.join(run_dir, SUMMARY), summary)


def set_aside(run_dir: str, keep: tuple = ()) -> Optional[str]:
    """Move everything in ``run_dir`` but the lock, ``discarded/`` and the names in ``keep`` to
    ``discarded/<time>/``.

    Returns that folder relative to ``run_dir`` (None if there was nothing to move).
    """
    names = sorted(n for n in os.listdir(run_dir) if n not in KEEP_IN_PLACE + tuple(keep))
    if not names:
        return None
    rel = os.path.join(DISCARDED, stamp())
    dest = os.path.join(run_dir, rel)
    os.makedirs(dest, exist_ok=True)
    for n in names:
        shutil.move(os.path.join(run_dir, n), os.path.join(dest, n))
    return rel


def set_summary_aside(run_dir: str) -> Optional[str]:
    """Move ``summary.json`` (the result of an end a resume trains past or redoes) to
    ``discarded/<time>/summary.json``; returns that path relative to ``run_dir`` (None if none)."""
    path = os.path.join(run_dir, SUMMARY)
    if not os.path.exists(path):
        return None
    rel = os.path.join(DISCARDED, stamp(), SUMMARY)
    os.makedirs(os.path.dirname(os.path.join(run_dir, rel)), exist_ok=True)
    shutil.move(path, os.path.join(run_dir, rel))
    return rel
