"""Whether a checkpoint is its run directory's own.

A run directory records what it runs: a run's ``run_info.json``, or a
comparison task's ``task.json``. A checkpoint whose metadata holds another
env, another value of a Config field that no resume may change, or other
runs than that record is foreign: :func:`foda_jax.runner.rundir.checkpoint.read_meta`
refuses it with the reason :func:`foreign_to_run` gives.
"""
from __future__ import annotations

import json
import os
from typing import Optional

from foda_jax.config import LEARNERS, RESUMABLE_FIELDS
from foda_jax.layout import FIELDS as LAYOUT_FIELDS
from foda_jax.runner.options import FIELDS as OPTION_FIELDS


# What a run directory records of itself: a run's run_info.json, else a comparison task's task.json.
RUN_RECORDS = ("run_info.json", "task.json")


def run_record_of(run_dir: str):
    """(file name, saved Config dict, labels or None) of ``run_dir``'s own record
    (:data:`RUN_RECORDS`), or None when neither file is there and readable."""
    for name in RUN_RECORDS:
        try:
            with open(os.path.join(run_dir, name)) as f:
                info = json.load(f)
        except (OSError, ValueError):
            continue
        if isinstance(info, dict) and isinstance(info.get("config"), dict):
            return name, info["config"], info.get("labels")
    return None


def fixed_fields(config: dict) -> dict:
    """The fields of a saved Config dict that no resume may change (all but
    :data:`foda_jax.config.RESUMABLE_FIELDS`, and the Layout fields and run options an older foda_jax
    saved among them: how it compiled and was driven, not what it computed), JSON-normalised;
    ``learners`` as the sorted set of learners compiled in (a record may name them or leave them
    to the method)."""
    d = json.loads(json.dumps(config, default=str))
    out = {k: v for k, v in d.items()
           if k not in RESUMABLE_FIELDS and k not in LAYOUT_FIELDS and k not in OPTION_FIELDS and k != "learners"}
    learners = d.get("learners")
    out["learners"] = sorted(LEARNERS.get(d.get("method"), ()) if learners is None else learners)
    return out


def mismatch(meta: dict, config: dict, labels, source: str) -> Optional[str]:
    """Why checkpoint metadata ``meta`` is not of the run whose record ``source`` holds ``config``
    and ``labels`` (its env first, then any other field that no resume changes, then its runs),
    or None. Fields only one side has (another foda_jax version's) are not compared."""
    mine, theirs = fixed_fields(meta["config"]), fixed_fields(config)
    for k in sorted(set(mine) & set(theirs), key=lambda k: (k != "env", k)):
        if mine[k] != theirs[k]:
            return f"its {k} is {mine[k]!r}, the run's {source} says {theirs[k]!r}"
    if labels is not None and json.loads(json.dumps(labels)) != json.loads(json.dumps(meta["labels"])):
        return f"it holds other runs than the run's {source} ({len(meta['labels'])} vs {len(labels)} labels)"
    return None


def foreign_to_run(run_dir: str, meta: dict) -> Optional[str]:
    """:func:`mismatch` of ``meta`` against ``run_dir``'s own record; None also when the run has no
    readable record (a damaged run_info.json is rebuilt from the checkpoint by a resume)."""
    record = run_record_of(run_dir)
    return None if record is None else mismatch(meta, record[1], record[2], record[0])
