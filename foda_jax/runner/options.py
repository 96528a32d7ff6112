"""How a run is driven from the host: the frozen :class:`RunOptions`.

A :class:`foda_jax.config.Config` is what a run computes (its identity, saved
in every checkpoint); a ``RunOptions`` is how the host drives it: the chunk
length, the evaluation and checkpoint cadence, what is kept, the progress
bar, the devices, the NaN test hook. No option changes a bit of what a run
computes (chunks end on multiples of ``chunk_steps``, evaluations derive
their keys from the run's key and the step). Each field's ``resume``
metadata says what a ``--resume`` does with it:

* ``"saved"``: recorded in ``run_info.json`` and every checkpoint; a resume
  takes the flag's value, else the saved one (``chunk_steps`` only where it
  divides the checkpoint's env step);
* ``"process"``: how this process runs (never read back): the flag's value,
  else the default. The NaN test hook is one: it applies to the process
  given it only.

``flag`` metadata names the CLI flag (its argparse dest) where it is not
the field's name; ``negated``: the flag is the field's opposite
(``--no-progress``).
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Tuple

from foda_jax.errors import ConfigError

RESUME_RULES = ("saved", "process")
# Fields a Config of an older foda_jax held: a saved config dict with them still loads, and they
# become the run's saved options (foda_jax.runner.rundir.checkpoint.config_from_dict, saved_options).
MOVED_FROM_CONFIG = ("chunk_steps", "eval_episodes", "debug_nan_at_step", "debug_nan_runs")


def _option(default, resume: str, flag: Optional[str] = None, negated: bool = False):
    """A RunOptions field: its default, its resume rule (:data:`RESUME_RULES`) and its flag."""
    return dataclasses.field(default=default, metadata={"resume": resume, "flag": flag, "negated": negated})


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """Host-side settings of a run (hashable; never mutated); none changes what it computes."""

    # env steps per jitted chunk (the scan loop) or per logged chunk (the host loop)
    chunk_steps: int = _option(1_000, "saved")
    # env steps between evaluations (an evaluation always ends the run); <= 0: only at the end
    eval_every: int = _option(5_000, "saved")
    eval_episodes: int = _option(5, "saved")  # episodes per evaluation
    # env steps between checkpoints (0: only at the end) and checkpoints kept
    checkpoint_every: int = _option(5_000, "saved")
    keep: int = _option(3, "saved")
    keep_policies: int = _option(3, "saved")  # policy exports kept per run besides its best
    progress: bool = _option(True, "process", flag="no_progress", negated=True)
    devices: Optional[int] = _option(None, "process")  # shard the runs over N devices; None: all
    precompile: bool = _option(False, "process")  # compile ahead in background threads
    stop_on_diverge: bool = _option(False, "process")  # stop every run at the first diverged one
    workers: Optional[int] = _option(None, "process", flag="host_workers")  # host loop: env worker processes
    # test hook (docs/runs.md): from the first chunk boundary at or after this env step, every
    # replay reward of the runs debug_nan_runs (indices; empty: all) is set to NaN; -1: off
    debug_nan_at_step: int = _option(-1, "process")
    debug_nan_runs: Tuple[int, ...] = _option((), "process")

    def validate(self) -> "RunOptions":
        """Raise ConfigError with one line naming the first bad field; return self."""
        for f in ("chunk_steps", "eval_episodes"):
            if getattr(self, f) <= 0:
                raise ConfigError(f"{f} must be positive, got {getattr(self, f)}")
        if self.checkpoint_every < 0 or self.keep < 1:
            raise ConfigError(f"checkpoint interval must be >= 0 and keep >= 1, got "
                              f"{self.checkpoint_every}, {self.keep}")
        if self.keep_policies < 0:
            raise ConfigError(f"keep_policies must be >= 0, got {self.keep_policies}")
        if self.workers is not None and self.workers < 0:
            raise ConfigError(f"workers must be >= 0, got {self.workers}")
        return self


FIELDS = tuple(f.name for f in dataclasses.fields(RunOptions))
SAVED = tuple(f.name for f in dataclasses.fields(RunOptions) if f.metadata["resume"] == "saved")
PROCESS = tuple(f.name for f in dataclasses.fields(RunOptions) if f.metadata["resume"] == "process")
# field -> its flag's argparse dest
FLAGS = {f.name: f.metadata["flag"] or f.name for f in dataclasses.fields(RunOptions)}
_NEGATED = frozenset(f.name for f in dataclasses.fields(RunOptions) if f.metadata["negated"])


def from_flags(values: dict) -> dict:
    """The option fields of the flags in ``values`` (argparse dest -> value; absent flags left
    out): field -> value, a negated flag turned over, lists as tuples."""
    out = {}
    for field, flag in FLAGS.items():
        if flag in values:
            v = values[flag]
            out[field] = (not v) if field in _NEGATED else tuple(v) if isinstance(v, list) else v
    return out


def to_dict(options: RunOptions) -> dict:
    """A RunOptions as a JSON-ready dict (tuples -> lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(options).items()}


def saved_options(meta: dict) -> dict:
    """The saved options (:data:`SAVED`) that checkpoint or run_info metadata ``meta`` records:
    its ``options``, with those an older foda_jax kept in its ``config``; a missing one is left out."""
    config = meta.get("config") if isinstance(meta.get("config"), dict) else {}
    recorded = meta.get("options") if isinstance(meta.get("options"), dict) else {}
    merged = {**{k: config[k] for k in MOVED_FROM_CONFIG if k in config}, **recorded}
    return {k: merged[k] for k in SAVED if merged.get(k) is not None}
