"""A comparison's task directory: its identity, what a resume compares, its checkpoints.

Each task of a suite trains in ``RESULTS_DIR/<task>/``. ``task.json`` holds the
task's identity (its Config, chunk length, evaluation episodes and run labels) and
the Layout it compiled with;
``--resume`` continues the task only when the identity it would run under
compares equal, with the saved layout (:func:`foda_jax.layout.resumed`), and
restores the newest verified checkpoint (:mod:`foda_jax.runner.rundir.checkpoint`), cutting the
folder back to it as a run directory's resume does (:func:`foda_jax.runner.rundir.cut_back`).
A task is finished when its ``summary.json`` exists, which the loop writes at the
end as in any run directory (a ``foda-train --resume`` that extends the task sets it
aside and writes it again); its per-run CSVs are :func:`export_runs`'.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, List, Optional

from foda_jax import layout as layouts
from foda_jax.config import Config, ConfigError
from foda_jax.layout import Layout
from foda_jax.runner.rundir import atomic, checkpoint, lifecycle as rundir, repair
from foda_jax.runner import options as run_options
from foda_jax.runner.options import RunOptions
from foda_jax.runner.report import names

# The run options a comparison's task keeps as its identity: a --resume of the suite that would
# change them is refused (a task's chunks and evaluations stay those it started with).
IDENTITY_OPTIONS = ("chunk_steps", "eval_episodes")
FIRST_COLUMNS = ("task", "variant", "method", "seed", "eta0", "lfiw_temp", "env_steps", "eval_return",
                 "eval_success", "train_return", "train_success")


def run_stem(label: Dict[str, object]) -> str:
    """Per-run CSV file stem, the run's name: ``<method>_seed<k>`` or ``foda_eta0-5_seed<k>`` in a sweep."""
    return names.run_name(label)


def export_runs(task_dir: str, task: str) -> List[str]:
    """Split ``task_dir/metrics.csv`` into one CSV per run (``<stem>.csv``); returns the paths.

    Rows repeated by a resume (logged after the last checkpoint, then redone)
    are de-duplicated, keeping the later one.
    """
    import pandas as pd

    src = os.path.join(task_dir, "metrics.csv")
    if not os.path.exists(src):
        return []
    df = pd.read_csv(src)
    df = df.drop_duplicates(subset=["run", "env_steps"], keep="last").sort_values(["run", "env_steps"])
    df.insert(0, "task", task)
    cols = [c for c in FIRST_COLUMNS if c in df] + sorted(c for c in df if c not in FIRST_COLUMNS and c != "run")
    paths = []
    for _, g in df.groupby("run", sort=True):
        path = os.path.join(task_dir, run_stem(g.iloc[0].to_dict()) + ".csv")
        g[cols].to_csv(path, index=False)
        paths.append(path)
    return paths


def is_task_dir(run_dir: str) -> bool:
    """Whether ``run_dir`` is a comparison's task directory (it holds ``task.json``)."""
    return os.path.exists(os.path.join(run_dir, "task.json"))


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
    if restored.step > run_spec.cfg.total_steps:
        raise ConfigError(f"--resume: {task_dir} was extended to env step {restored.step} (past this suite's "
                          f"{run_spec.cfg.total_steps}) by foda-train --resume; finish it with foda-train --resume")
    dropped = rundir.cut_back(task_dir, restored)[1]  # and the checkpoints and exports made after it
    print(f"{os.path.basename(task_dir)}: resuming at env step {restored.step} (dropped {dropped} metrics "
          "rows logged after that checkpoint)")
    return restored


def task_identity(cfg: Config, run_labels, layout: Optional[Layout] = None,
                  options: Optional[RunOptions] = None) -> dict:
    """What must not change between a run and its --resume (config, the :data:`IDENTITY_OPTIONS`
    of ``options`` and run labels), with the ``layout`` it compiles with (not compared: a resume
    keeps it, :func:`saved_layout`)."""
    c = dataclasses.asdict(cfg)
    c["learners"] = sorted(cfg.active_learners)
    c["hidden"] = list(cfg.hidden)
    opts = {k: getattr(options or RunOptions(), k) for k in IDENTITY_OPTIONS}
    return {"config": c, "options": opts, "labels": run_labels,
            **({"layout": layouts.to_dict(layout)} if layout else {})}


def comparable_identity(identity: dict) -> dict:
    """``identity`` as --resume compares it: fields added to Config since it was saved filled
    in at their defaults, removed ones dropped where they hold the value that ran as now
    (older results dirs resume as long as what they ran is unchanged), the Layout's dropped
    and the run options taken out (an older foda_jax saved both among the Config's; of the
    options, the :data:`IDENTITY_OPTIONS` are compared, the NaN test hook is the process's)."""
    defaults = json.loads(json.dumps(task_identity(Config(), None)["config"]))
    saved = identity["config"]
    config = {k: v for k, v in {**defaults, **saved}.items()
              if not checkpoint.removed_as_now(k, v) and k not in layouts.FIELDS
              and k not in run_options.MOVED_FROM_CONFIG}
    opts = {**{k: saved[k] for k in IDENTITY_OPTIONS if k in saved}, **(identity.get("options") or {})}
    return {"config": config, "options": {k: opts.get(k, getattr(RunOptions(), k)) for k in IDENTITY_OPTIONS},
            "labels": identity.get("labels")}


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
            diff = sorted(k for part in ("config", "options") for k in set(old[part]) | set(new[part])
                          if old[part].get(k) != new[part].get(k))
            raise ConfigError(f"--resume: {task_dir} was made with other settings "
                              f"(differs in: {', '.join(diff) or 'runs/labels'}); rerun the same command")
        return "done" if os.path.exists(os.path.join(task_dir, repair.SUMMARY)) else "resume"
    os.makedirs(task_dir, exist_ok=True)
    atomic.write_json(meta, identity)
    return "fresh"


def set_aside(task_dir: str) -> Optional[str]:
    """Move the files of a start that left no finished checkpoint (logs, exports, unfinished
    checkpoints) to ``discarded/<time>/``, as ``foda-train``'s restart does; ``task.json`` stays.
    Returns that folder relative to ``task_dir`` (None if there was nothing to move)."""
    return repair.set_aside(task_dir, keep=("task.json",))


def task_layout(task_dir: str, resume: bool, args) -> Layout:
    """The Layout ``task_dir``'s task compiles with: with ``resume``, the one its task.json records
    changed by the layout flags of ``args`` as each field's rule says (:func:`foda_jax.layout.resumed`);
    else the flags' (:func:`foda_jax.flags.layout_from_args`)."""
    from foda_jax import flags

    saved = saved_layout(task_dir) if resume else None
    if saved is None:
        return flags.layout_from_args(args)
    return layouts.resumed(saved, {name: getattr(args, name) for name in flags.LAYOUT_FLAGS})


def saved_layout(task_dir: str) -> Optional[Layout]:
    """The Layout ``task_dir/task.json`` records (:func:`foda_jax.layout.from_meta`), or None without one."""
    meta = os.path.join(task_dir, "task.json")
    return layouts.from_meta(atomic.read_json(meta)) if os.path.exists(meta) else None
