"""Optional Weights & Biases tracking (``--track``; off by default).

One W&B run per program: its config (:func:`wandb_config`) holds the Config
fields the runs share and every run's own record by run name
(:func:`foda_jax.runner.records.run_record`), and each metric is logged as
``<run name>/<group>/<metric>`` (the run names and groups of the TensorBoard
logs, :mod:`foda_jax.runner.tensorboard`) at its env step.
``wandb`` is imported only when tracking is on; if it is not installed,
:func:`open_tracker` raises a one-line :class:`TrackingError` (CLI exit 2)
before anything runs.
"""
from __future__ import annotations

import os
from typing import Mapping, Optional, Sequence

import numpy as np

from foda_jax.runner import names, records, tensorboard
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


def wandb_config(labels: Sequence[Mapping[str, object]], config: Optional[Mapping[str, object]]) -> dict:
    """The W&B run's config: ``{"config": the shared Config fields, "runs": {run name: its record}}``."""
    return {"config": records.shared_config(config),
            "runs": {rec["name"]: rec for rec in records.run_records(config, labels)}}


class WandbTracker:
    """Logs a program's per-run metrics to one W&B run (see the module docstring)."""

    def __init__(self, run_dir: str, labels: Sequence[Mapping[str, object]], config: Mapping[str, object],
                 project: str = DEFAULT_PROJECT, entity: Optional[str] = None):
        wandb = require_wandb()
        self.names = names.run_names(labels)
        name = os.path.basename(os.path.abspath(run_dir))
        self.run = wandb.init(project=project, entity=entity, name=name, dir=run_dir,
                              config=wandb_config(labels, config))

    def scalars(self, env_steps: int, per_run: Mapping[str, Sequence[float]]) -> None:
        """Log metric -> [R] values (finite ones) at ``env_steps``."""
        row = {}
        for metric, values in per_run.items():
            for n, v in zip(self.names, np.asarray(values, float).reshape(-1)):
                if np.isfinite(v):
                    row[f"{n}/{tensorboard.tag(metric)}"] = float(v)
        if row:
            self.run.log({"env_steps": env_steps, **row}, step=int(env_steps))

    def speed(self, env_steps: int, values: Mapping[str, float]) -> None:
        """Log program-wide speed values at ``env_steps``."""
        self.run.log({"env_steps": env_steps, **{tensorboard.tag(k): float(v) for k, v in values.items()}},
                     step=int(env_steps))

    def close(self) -> None:
        """Finish the W&B run."""
        self.run.finish()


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
