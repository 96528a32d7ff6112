"""Optional Weights & Biases tracking (``--track``; off by default), the way CleanRL does it.

One W&B run per training run (each method, grid point and seed of a
program), named ``<run directory>/<run name>`` and grouped by task and
variant (``cheetah-run/foda``: a group's runs are its seeds), with the run's
own record as its config (:func:`foda_jax.runner.report.records.run_record`:
method, seed, the Hyper fields its method reads, its learners, the shared
Config fields). Each metric is logged as ``<group>/<metric>`` (the
TensorBoard tags, :mod:`foda_jax.runner.report.tensorboard`) at its env step. The
W&B run ids are kept in ``RUN_DIR/wandb_runs.json``, so a ``--resume``
continues the same W&B runs (``resume="allow"``). ``wandb`` (0.19.10 or
newer: several runs in one process) is imported only when tracking is on;
if it is not installed, :func:`open_tracker` raises a one-line
:class:`TrackingError` (CLI exit 2) before anything runs.
"""
from __future__ import annotations

import json
import os
from typing import Dict, Mapping, Optional, Sequence

import numpy as np

from foda_jax.runner.report import names, records, tensorboard
from foda_jax.runner.rundir import atomic
from foda_jax.config import ConfigError

DEFAULT_PROJECT = "foda_jax"


class TrackingError(ConfigError):
    """Tracking was asked for and cannot start; one line, CLI exit 2."""


def require_wandb():
    """The wandb module, or TrackingError if it is not installed."""
    try:
        import wandb
    except ImportError:
        raise TrackingError("--track needs the wandb package, which is not installed "
                            "(pip install wandb), or leave --track off") from None
    return wandb


def wandb_configs(labels: Sequence[Mapping[str, object]], config: Optional[Mapping[str, object]]) -> dict:
    """Each W&B run's config by run name: the run's own record."""
    return {rec["name"]: rec for rec in records.run_records(config, labels)}


def group_of(label: Mapping[str, object], labels: Sequence[Mapping[str, object]], env: str) -> str:
    """The W&B group of a run: ``<task>/<variant>`` (the run's name less its seed)."""
    return f"{env}/{names.group_name(label, labels)}"


IDS_FILE = "wandb_runs.json"


def run_ids(run_dir: str, run_names: Sequence[str], new_id) -> Dict[str, str]:
    """The W&B run id of each run: those ``RUN_DIR/wandb_runs.json`` holds (a resume continues
    them), new ones (``new_id()``) for the rest, written back."""
    path = os.path.join(run_dir, IDS_FILE)
    ids = {}
    if os.path.exists(path):
        with open(path) as f:
            ids = dict(json.load(f))
    out = {n: ids.get(n) or new_id() for n in run_names}
    if out != ids:
        atomic.write_json(path, out)
    return out


class WandbTracker:
    """Logs each run's metrics to its own W&B run (see the module docstring)."""

    def __init__(self, run_dir: str, labels: Sequence[Mapping[str, object]], config: Mapping[str, object],
                 project: str = DEFAULT_PROJECT, entity: Optional[str] = None):
        wandb = require_wandb()
        self.names = names.run_names(labels)
        base = os.path.basename(os.path.abspath(run_dir))
        ids = run_ids(run_dir, self.names, wandb.util.generate_id)
        configs = wandb_configs(labels, config)
        env = str((config or {}).get("env", "task"))
        self.runs = [wandb.init(project=project, entity=entity, name=f"{base}/{n}", id=ids[n], resume="allow",
                                group=group_of(lab, labels, env), job_type=str(lab["method"]),
                                tags=[env, str(lab["method"])], dir=run_dir, config=configs[n],
                                reinit="create_new")
                     for n, lab in zip(self.names, labels)]

    def scalars(self, env_steps: int, per_run: Mapping[str, Sequence[float]]) -> None:
        """Log each run's finite metrics ([R] values per metric) to its W&B run at ``env_steps``."""
        rows = [{} for _ in self.names]
        for metric, values in per_run.items():
            for row, v in zip(rows, np.asarray(values, float).reshape(-1)):
                if np.isfinite(v):
                    row[tensorboard.tag(metric)] = float(v)
        for run, row in zip(self.runs, rows):
            if row:
                run.log({"env_steps": env_steps, **row}, step=int(env_steps))

    def speed(self, env_steps: int, values: Mapping[str, float]) -> None:
        """Log the program-wide speed values to every run at ``env_steps``."""
        row = {"env_steps": env_steps, **{tensorboard.tag(k): float(v) for k, v in values.items()}}
        for run in self.runs:
            run.log(row, step=int(env_steps))

    def close(self) -> None:
        """Finish every W&B run."""
        for run in self.runs:
            run.finish()


def open_tracker(enabled: bool, run_dir: str, labels, config, project: str = DEFAULT_PROJECT,
                 entity: Optional[str] = None) -> Optional[WandbTracker]:
    """A :class:`WandbTracker` if ``enabled`` (TrackingError without wandb), else None."""
    if not enabled:
        return None
    return WandbTracker(run_dir, labels, config, project, entity)


class CallbackSink:
    """Calls ``callback(env_steps, {run name: {metric: value}})`` wherever the logs write a
    program's metrics (each chunk's training metrics, and ``eval_return`` at evaluations);
    non-finite values are left out. ``foda_jax.fit``'s progress callback."""

    def __init__(self, callback, labels: Sequence[Mapping[str, object]]):
        self.callback, self.names = callback, names.run_names(labels)

    def scalars(self, env_steps: int, per_run: Mapping[str, Sequence[float]]) -> None:
        """Pass the chunk's finite metrics on, run by run."""
        rows = {n: {} for n in self.names}
        for metric, values in per_run.items():
            for n, v in zip(self.names, np.asarray(values, float).reshape(-1)):
                if np.isfinite(v):
                    rows[n][metric] = float(v)
        self.callback(int(env_steps), rows)

    def speed(self, env_steps: int, values: Mapping[str, float]) -> None:
        """Speed values are not passed on."""

    def close(self) -> None:
        """Nothing to close."""


class Fanout:
    """Several sinks as one tracker."""

    def __init__(self, sinks):
        self.sinks = list(sinks)

    def scalars(self, env_steps, per_run):
        """Each sink's ``scalars``."""
        for s in self.sinks:
            s.scalars(env_steps, per_run)

    def speed(self, env_steps, values):
        """Each sink's ``speed``."""
        for s in self.sinks:
            s.speed(env_steps, values)

    def close(self):
        """Each sink's ``close``."""
        for s in self.sinks:
            s.close()


def with_callback(tracker, callback, labels):
    """``tracker`` with a :class:`CallbackSink` for ``callback`` beside it (``tracker`` alone when
    ``callback`` is None; the sink alone when ``tracker`` is None)."""
    if callback is None:
        return tracker
    sink = CallbackSink(callback, labels)
    return sink if tracker is None else Fanout([tracker, sink])
