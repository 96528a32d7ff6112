"""A comparison's task directory: an ordinary run directory, with ``task.json`` and per-run CSVs.

Each task of a suite trains in ``RESULTS_DIR/<task>/``. As for ``foda-train
--resume``, the metadata of its newest checkpoint is its identity
(:func:`open_task`): ``--resume`` continues it from that checkpoint when no Config
field that a resume may not change differs (``--steps`` may grow), with the
checkpoint's Layout (:func:`foda_jax.layout.resumed`), cutting the folder back to
it as a run directory's resume does (:func:`foda_jax.runner.rundir.cut_back`); a
task with no finished checkpoint starts again. ``task.json`` records the task as it
runs (Config, chunk length, evaluation episodes, run labels, Layout) for a reader.
A task is finished when its newest checkpoint is at (or past) its last step; the loop writes
``summary.json`` then, as in any run directory. Its per-run CSVs are
:func:`export_runs`'.
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Dict, List, Optional

from foda_jax import layout as layouts
from foda_jax.config import Config, ConfigError, changed_fields
from foda_jax.layout import Layout
from foda_jax.runner.rundir import atomic, checkpoint, failures, lifecycle as rundir, repair
from foda_jax.runner import options as run_options
from foda_jax.runner.options import RunOptions
from foda_jax.runner.report import names

# The run options a comparison's task keeps as its identity: a --resume of the suite that would
# change them is refused (a task's chunks and evaluations stay those it started with).
IDENTITY_OPTIONS = ("chunk_steps", "eval_episodes")
TASK_JSON = "task.json"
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
    return os.path.exists(os.path.join(run_dir, TASK_JSON))


@dataclasses.dataclass(frozen=True)
class Start:
    """How a comparison's task starts (:func:`open_task`): ``status`` "fresh", "resume" or
    "done"; the Layout it compiles with; ``meta``, the metadata of the checkpoint it resumes
    from (None when fresh)."""

    status: str
    layout: Layout
    meta: Optional[dict] = None


def open_task(task_dir: str, cfg: Config, labels, options: RunOptions, layout: Layout, layout_flags: dict,
              resume: bool) -> Start:
    """Check ``task_dir`` for a task of ``cfg`` and ``labels`` and write its ``task.json``.

    A folder holding results needs ``resume``. With a finished checkpoint, its
    metadata is the task's identity, as for ``foda-train --resume``: a Config
    field no resume may change (all but ``total_steps``), the runs or the
    :data:`IDENTITY_OPTIONS` differing are refused in one line naming them, and
    the task compiles with the checkpoint's Layout changed by ``layout_flags``
    as each field's rule says (:func:`foda_jax.layout.resumed`); a larger
    ``total_steps`` extends it, and a checkpoint at or past ``total_steps`` is
    "done". Without one it starts again ("fresh", with ``layout``: the caller
    sets the old start's files aside).
    """
    held = any(os.path.exists(os.path.join(task_dir, n)) for n in (TASK_JSON, repair.METRICS, "checkpoints"))
    if held and not resume:
        raise ConfigError(f"{task_dir} already holds results; pass --resume to continue "
                          "them, or choose another --run-dir")
    meta = None
    if held and failures.has_finished_checkpoint(checkpoint.checkpoint_dir(task_dir)):
        meta = checkpoint.peek(task_dir)
        _check_same(task_dir, meta, cfg, labels, options)
        layout = layouts.resumed(layouts.from_meta(meta), layout_flags)
    os.makedirs(task_dir, exist_ok=True)
    atomic.write_json(os.path.join(task_dir, TASK_JSON), task_identity(cfg, labels, layout, options))
    if meta is None:
        return Start("fresh", layout)
    if meta["env_steps"] >= cfg.total_steps:  # past it: a foda-train --resume extended the task
        if not os.path.exists(os.path.join(task_dir, repair.SUMMARY)):  # killed after its last checkpoint
            print(rundir.complete(task_dir, meta, cfg.total_steps))
        return Start("done", layout, meta)
    return Start("resume", layout, meta)


def _check_same(task_dir: str, meta: dict, cfg: Config, labels, options: RunOptions) -> None:
    """Refuse (ConfigError, one line) a task whose checkpoint metadata ``meta`` holds another
    value of a Config field no resume may change, other runs, or other :data:`IDENTITY_OPTIONS`."""
    saved = checkpoint.config_from_dict(meta["config"])
    bad = changed_fields(saved, cfg)
    if bad:
        f = bad[0]
        raise ConfigError(f"--resume: cannot change {f} (saved {getattr(saved, f)!r}, given {getattr(cfg, f)!r}); "
                          f"{task_dir} keeps the settings it started with")
    if json.loads(json.dumps(meta["labels"])) != json.loads(json.dumps(labels)):
        raise ConfigError(f"--resume: {task_dir} holds other runs ({len(meta['labels'])} against {len(labels)}: "
                          "--method, --num-seeds, --seed, --eta0); rerun the same command")
    recorded = run_options.saved_options(meta)
    for k in IDENTITY_OPTIONS:
        if k in recorded and recorded[k] != getattr(options, k):
            raise ConfigError(f"--resume: cannot change {k} (saved {recorded[k]!r}, given {getattr(options, k)!r}); "
                              f"{task_dir} keeps its chunks and evaluations")


def restore_checkpoint(task_dir: str, start: Start):
    """The checkpoint :func:`open_task` chose (``start.meta``), verified, with the folder cut back
    to it (newer checkpoints, exports and metrics.csv rows) and the summary of an end it now
    trains past set aside."""
    restored = checkpoint.load(task_dir, step=start.meta["env_steps"])
    dropped = rundir.cut_back(task_dir, restored)[1]  # and the checkpoints and exports made after it
    old_summary = repair.set_summary_aside(task_dir)
    print(f"{os.path.basename(task_dir)}: resuming at env step {restored.step} (dropped {dropped} metrics "
          "rows logged after that checkpoint" + (f"; moved the old summary.json to {old_summary}" if old_summary
                                                 else "") + ")")
    return restored


def task_identity(cfg: Config, run_labels, layout: Optional[Layout] = None,
                  options: Optional[RunOptions] = None) -> dict:
    """``task.json``'s record of a task: its config, the :data:`IDENTITY_OPTIONS` of ``options``,
    its run labels and the ``layout`` it compiles with (a resume compares the checkpoint's
    metadata, :func:`open_task`; this file names the task for a reader and for
    :mod:`foda_jax.runner.rundir.ownership`)."""
    c = dataclasses.asdict(cfg)
    c["learners"] = sorted(cfg.active_learners)
    c["hidden"] = list(cfg.hidden)
    opts = {k: getattr(options or RunOptions(), k) for k in IDENTITY_OPTIONS}
    return {"config": c, "options": opts, "labels": run_labels,
            **({"layout": layouts.to_dict(layout)} if layout else {})}


def set_aside(task_dir: str) -> Optional[str]:
    """Move the files of a start that left no finished checkpoint (logs, exports, unfinished
    checkpoints) to ``discarded/<time>/``, as ``foda-train``'s restart does; ``task.json`` stays.
    Returns that folder relative to ``task_dir`` (None if there was nothing to move)."""
    return repair.set_aside(task_dir, keep=(TASK_JSON,))
