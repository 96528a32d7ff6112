"""A comparison's task directory: its identity, what a resume compares, its checkpoints.

Each task of a suite trains in ``RESULTS_DIR/<task>/``. ``task.json`` holds the
task's identity (its Config and run labels); ``--resume`` continues the task
only when the identity it would run under compares equal, and restores the
newest verified checkpoint (:mod:`foda_jax.runner.checkpoint`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from typing import Optional

from foda_jax.config import Config, ConfigError
from foda_jax.runner import atomic, checkpoint


def open_checkpoints(task_dir: str, run_spec, every: int, keep: int, eval_every: int):
    """A :class:`foda_jax.runner.checkpoint.Manager` for ``task_dir``.

    Its metadata carries the loop options but no CLI argv, so
    ``python -m foda_jax.train --resume <task_dir>`` can also continue one task.
    """
    options = {"eval_every": eval_every, "checkpoint_every": every, "keep": keep}
    return checkpoint.Manager(task_dir, run_spec, every, keep, meta={"options": options})


def restore_checkpoint(task_dir: str, run_spec):
    """The newest verified checkpoint of ``task_dir`` (metrics.csv cut back to it), or None if none."""
    if not os.path.isdir(checkpoint.checkpoint_dir(task_dir)):
        return None
    try:
        restored = checkpoint.load(task_dir)
    except checkpoint.CheckpointError as e:
        if "no finished checkpoint" in str(e):
            return None
        raise
    if [dict(lab) for lab in restored.run_spec.labels] != run_spec.labels:
        raise ConfigError(f"--resume: the checkpoint in {task_dir} holds other runs; rerun the same command")
    dropped = checkpoint.truncate_metrics(task_dir, restored.meta)
    checkpoint.discard_after(task_dir, restored.step)  # exports made after it
    print(f"{os.path.basename(task_dir)}: resuming at env step {restored.step} (dropped {dropped} metrics "
          "rows logged after that checkpoint)")
    return restored


def task_identity(cfg: Config, run_labels) -> dict:
    """What must not change between a run and its --resume (config and run labels)."""
    c = dataclasses.asdict(cfg)
    c["learners"] = sorted(cfg.active_learners)
    c["hidden"] = list(cfg.hidden)
    c["debug_nan_runs"] = list(cfg.debug_nan_runs)  # as task.json holds it
    return {"config": c, "labels": run_labels}


# Config fields --resume does not compare: how the programs are laid out, not what they compute
NOT_COMPARED = ("concurrent_kernels", "group_runs")


def comparable_identity(identity: dict) -> dict:
    """``identity`` as --resume compares it: fields added to Config since it was saved filled
    in at their defaults, removed ones dropped where they hold the value that ran as now
    (older results dirs resume as long as what they ran is unchanged), :data:`NOT_COMPARED`
    ones dropped."""
    defaults = json.loads(json.dumps(task_identity(Config(), None)["config"]))
    config = {k: v for k, v in {**defaults, **identity["config"]}.items()
              if not checkpoint.removed_as_now(k, v) and k not in NOT_COMPARED}
    return {**identity, "config": config}


def prepare_task_dir(task_dir: str, identity: dict, resume: bool) -> str:
    """Check ``task_dir`` against ``identity``: returns "done", "resume" or "fresh"."""
    meta = os.path.join(task_dir, "task.json")
    if os.path.exists(meta):
        if not resume:
            raise ConfigError(f"{task_dir} already holds results; pass --resume to continue "
                              "them, or choose another --run-dir")
        old = comparable_identity(atomic.read_json(meta))
        new = comparable_identity(identity)
        if old != new:
            diff = sorted(k for k in set(old["config"]) | set(new["config"])
                          if old["config"].get(k) != new["config"].get(k))
            raise ConfigError(f"--resume: {task_dir} was made with other settings "
                              f"(differs in: {', '.join(diff) or 'runs/labels'}); rerun the same command")
        return "done" if os.path.exists(os.path.join(task_dir, "done.json")) else "resume"
    os.makedirs(task_dir, exist_ok=True)
    atomic.write_json(meta, identity)
    return "fresh"


def clear_logs(task_dir: str) -> None:
    """Remove logs of a start that left no checkpoint (the run restarts from step 0)."""
    for name in ("metrics.csv", "summary.json"):
        p = os.path.join(task_dir, name)
        if os.path.exists(p):
            os.remove(p)
    shutil.rmtree(os.path.join(task_dir, "tb"), ignore_errors=True)
    shutil.rmtree(os.path.join(task_dir, "policies"), ignore_errors=True)


def saved_config(task_dir: str) -> Optional[Config]:
    """The Config fields a resume keeps from ``task_dir/task.json`` (those the backend decided and
    that change results; ``concurrent_kernels`` and ``group_runs`` None: decided again), or None without one."""
    meta = os.path.join(task_dir, "task.json")
    if not os.path.exists(meta):
        return None
    saved = atomic.read_json(meta)["config"]
    return Config(flat_adam=bool(saved.get("flat_adam", False)), concurrent_kernels=None, group_runs=None)
