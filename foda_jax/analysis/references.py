"""Fixed reference scores for normalising final scores before aggregating them.

A task's final score x is mapped to ``(x - random) / (reference - random)``
with a (random, reference) pair that does not depend on the runs being
compared, so two methods at the random level score near 0 whatever the noise
between them (a min-max over the compared runs would stretch that noise to
[0, 1]).

Task names may be in any spelling :mod:`foda_jax.envs.registry` accepts
(``cheetah-run`` or ``CheetahRun``); they are looked up under ours.

* DM Control tasks (``foda_jax.envs.sim_names.DMC``): rewards are in [0, 1]
  per step over 1000-step episodes, so the score is return / 1000
  (random 0, reference 1000).
* MetaWorld tasks, and any task aggregated by ``eval_success``: the success
  rate as it is (random 0, reference 1).
* Builtin and Brax tasks: :data:`REFERENCES` below, one pair per task with
  where it comes from.
* Anything else (e.g. Brax ``humanoid``, or MetaWorld by return) needs a
  ``--refs FILE``; so can every task above, whose table entry the file replaces.

A refs file is JSON ``{"task": [random, reference], ...}`` (or
``{"task": {"random": r, "reference": x}}``) or CSV with the columns
``task,random,reference``.
"""
from __future__ import annotations

import csv
import json
import os
from typing import Dict, NamedTuple, Optional

import numpy as np

from foda_jax.envs import registry
from foda_jax.envs.sim_names import DMC


class Reference(NamedTuple):
    """A task's (random, reference) scores and where they come from."""

    random: float
    reference: float
    source: str


DMC_MAX_RETURN = 1000.0  # 1000 steps of reward at most 1

_D4RL = ("D4RL (Fu et al. 2020, 'D4RL: Datasets for Deep Data-Driven Reinforcement Learning'), "
         "REF_MIN_SCORE / REF_MAX_SCORE: returns of a uniform random policy and of an expert SAC policy "
         "on Gym MuJoCo. Brax's task has the same reward terms (forward velocity, healthy bonus, control "
         "cost) but its own simulator, so this is Gym's scale, not one measured on Brax")

REFERENCES: Dict[str, Reference] = {
    # builtin tasks: measured on foda_jax.envs.builtin, 10,000 episodes each
    "pendulum": Reference(-1226.7, -150.0,
                          "random: uniform actions, mean return -1226.7 (standard error 2.9); reference: "
                          "the solved task, about where the builtin pendulum comparison of docs/results.md "
                          "ends (its four methods' final means: -139 to -149)"),
    "pointmass": Reference(-85.6, 7.09,
                           "random: uniform actions, mean return -85.6 (standard error 0.4); reference: "
                           "a controller moving straight to the origin at full speed, mean return 7.09"),
    # Brax MuJoCo tasks
    "hopper": Reference(-20.272305, 3234.3, _D4RL),
    "halfcheetah": Reference(-280.178953, 12135.0, _D4RL),
    "walker2d": Reference(1.629008, 4592.3, _D4RL),
    "ant": Reference(-325.6, 3879.7, _D4RL),
}


def load_refs(path: str) -> Dict[str, Reference]:
    """Read a refs file (JSON or CSV, see the module docstring) into {task: Reference}."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"--refs file {path} does not exist")
    with open(path) as f:
        text = f.read()
    try:
        rows = _json_rows(json.loads(text)) if text.lstrip().startswith("{") else _csv_rows(text)
        out = {}
        for task, lo, hi in rows:
            lo, hi = float(lo), float(hi)
            if hi == lo:
                raise ValueError(f"task {task!r}: reference {hi} must differ from random {lo}")
            out[our_name(str(task))] = Reference(lo, hi, f"--refs {path}")
        return out
    except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
        raise ValueError(f"--refs {path}: expected task -> (random, reference) as JSON or a CSV with "
                         f"columns task,random,reference ({e})") from None


def _json_rows(obj):
    """(task, random, reference) rows of a JSON refs object."""
    for task, v in obj.items():
        lo, hi = (v["random"], v["reference"]) if isinstance(v, dict) else v
        yield task, lo, hi


def _csv_rows(text: str):
    """(task, random, reference) rows of a CSV refs file with a header line."""
    reader = csv.DictReader(text.splitlines())
    if reader.fieldnames is None or not {"task", "random", "reference"} <= set(reader.fieldnames):
        raise ValueError(f"CSV header {reader.fieldnames} lacks task,random,reference")
    for row in reader:
        yield row["task"], row["random"], row["reference"]


def our_name(task: str) -> str:
    """Our name of ``task`` when it is a known task in any accepted spelling (``CheetahRun``
    -> ``cheetah-run``), else ``task`` unchanged (a refs file may name tasks of its own)."""
    return registry.lookup(task) or task


def reference_for(task: str, metric: str, refs: Optional[Dict[str, Reference]] = None) -> Reference:
    """The (random, reference) pair that normalises ``task``'s final ``metric``.

    ``task`` in any spelling the registry accepts. ``refs`` (from
    :func:`load_refs`) wins over the built-in rules; a task with no pair raises
    ValueError naming the task and the ``--refs`` flag.
    """
    task = our_name(task)
    if refs and task in refs:
        return refs[task]
    if metric == "eval_success":
        return Reference(0.0, 1.0, "success rate, not rescaled")
    if metric == "eval_return":
        if task in DMC:
            return Reference(0.0, DMC_MAX_RETURN, "DM Control: return / 1000")
        if task in REFERENCES:
            return REFERENCES[task]
    metaworld = registry.family_of(task) == "host"
    kind = "a MetaWorld task's return" if metaworld and metric == "eval_return" else repr(metric)
    raise ValueError(f"no reference scores for task {task!r} ({kind}): pass --refs FILE with its "
                     "random and reference scores (JSON {\"task\": [random, reference]} or CSV task,random,reference)")


def normalise(scores, ref: Reference):
    """``(scores - random) / (reference - random)`` of an array of final scores (same shape)."""
    return (np.asarray(scores, np.float64) - ref.random) / (ref.reference - ref.random)


def normaliser(task: str, metric: str, refs: Optional[Dict[str, Reference]] = None):
    """(scores -> reference-normalised scores, True) for ``task``, or (scores as floats, False)
    where it has no reference pair: the scale that collapses and drops are judged on."""
    try:
        ref = reference_for(task, metric, refs)
    except ValueError:
        return (lambda x: np.asarray(x, np.float64)), False
    return (lambda x: normalise(x, ref)), True
