"""Diverged runs: one run gone non-finite is frozen and reported; the others go on.

The training program freezes a run whose losses, weights or learners go
NaN/Inf (:func:`foda_jax.train.freeze_diverged`): its state's ``diverged_at``
holds the env step, and its learners stay at their last finite values. At
every chunk boundary the loops (:mod:`foda_jax.runner.loop`,
:mod:`foda_jax.runner.host_loop`) hand the new state to a :class:`Watch`,
which prints one line per run that diverged in the chunk and raises
:class:`foda_jax.runner.report.logs.NonFiniteError` (CLI exit 3) once every run has
diverged, or at the first with ``stop_on_diverge`` (``--stop-on-diverge``).

The test hook :func:`poison` (``RunOptions.debug_nan_at_step`` with
``RunOptions.debug_nan_runs``) NaNs the replay rewards of chosen runs.
"""
from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence

import jax.numpy as jnp
import numpy as np

from foda_jax import train
from foda_jax.config import ConfigError
from foda_jax.runner.report import names
from foda_jax.runner.report.logs import NonFiniteError


def diverged_at(state) -> np.ndarray:
    """int [R]: the env step at which each run of the run-stacked ``state`` diverged, -1 if it has not."""
    return np.asarray(state.diverged_at).reshape(-1).astype(np.int64)


def causes(r: int, bits: np.ndarray, metrics: Optional[Dict[str, np.ndarray]], i: Optional[int]) -> List[str]:
    """What went non-finite in run ``r``: the :data:`train.LOSS_NAMES` whose chunk metric ([R, L])
    is non-finite at iteration ``i`` of the chunk, else those of its sticky ``bits`` [R]; ["parameters"]
    when neither names one (only the learners' values went NaN/Inf)."""
    flagged = [n for k, n in enumerate(train.LOSS_NAMES) if int(bits[r]) >> k & 1]
    if metrics is not None and i is not None:
        at_i = [n for n in train.LOSS_NAMES
                if (x := metrics.get("w_mean" if n == "weights" else n)) is not None
                and 0 <= i < np.shape(x)[1] and not np.isfinite(np.asarray(x)[r, i])]
        flagged = at_i or flagged
    return flagged or ["parameters"]


def stop_message(r: int, label, step: int, why: Sequence[str], last_good: Optional[int], every: bool) -> str:
    """The one line of :class:`NonFiniteError`: run ``r`` went non-finite (``why``) at env ``step``;
    ``every``: every run has diverged now. ``last_good``: as :meth:`Watch.check`'s returns."""
    kept = ("last good checkpoint kept" if last_good == -1 else "no checkpoint saved"
            if last_good is None else f"last good checkpoint: env step {last_good}")
    tail = " (every run has diverged)" if every else ""
    return f"non-finite {', '.join(why)} in run {r} ({label}) at env step {step}{tail}; stopped ({kept})"


def frozen_line(r: int, name: str, step: int, why: Sequence[str], going: int) -> str:
    """The line printed once when run ``r`` diverges and the ``going`` others go on."""
    return (f"run {r} ({name}) diverged at env step {step} (non-finite {', '.join(why)}); frozen, "
            f"the other {going} go on")


class Watch:
    """The host's check of the diverged flags at chunk boundaries.

    ``labels``: the runs' labels; ``state``: the run-stacked state the loop
    starts from (runs it already holds diverged, e.g. after a resume, are
    named once in a note and not again); ``stop_on_diverge``: raise at the
    first diverged run; ``log``: prints the lines.
    """

    def __init__(self, labels, state, stop_on_diverge: bool = False, log: Callable = print):
        self.labels, self.stop_on_diverge, self.log = labels, stop_on_diverge, log
        self.names = names.run_names(labels)
        self.known = diverged_at(state)
        for r in np.flatnonzero(self.known >= 0):
            log(f"note: run {r} ({self.names[r]}) diverged at env step {self.known[r]} before this "
                f"checkpoint; it stays frozen")

    def check(self, state, start_it: int, num_envs: int, metrics=None,
              last_good: Callable[[], Optional[int]] = lambda: -1) -> np.ndarray:
        """Report the runs that diverged in the chunk that began at iteration ``start_it``; returns
        ``diverged_at`` [R]. Raises NonFiniteError when every run has diverged, or any with
        ``stop_on_diverge``; ``last_good()`` then names the newest checkpoint's env step (None:
        none saved, -1: not known). ``metrics``: the chunk's per-iteration metrics ([R, L]
        arrays) that name the losses, or None."""
        at = diverged_at(state)
        new = np.flatnonzero((at >= 0) & (self.known < 0))
        self.known = at
        if new.size == 0:
            return at
        bits = np.asarray(state.nonfinite).reshape(-1)
        m = None if metrics is None else {k: np.asarray(v) for k, v in metrics.items()}
        why = {r: causes(r, bits, m, int(at[r]) // num_envs - 1 - start_it) for r in new}
        if self.stop_on_diverge or (at >= 0).all():
            # the first to diverge in this chunk, or (every run gone) the last
            r = int(min(new, key=lambda k: (at[k], k)) if self.stop_on_diverge else max(new, key=lambda k: (at[k], -k)))
            raise NonFiniteError(stop_message(r, self.labels[r], int(at[r]), why[r], last_good(),
                                              not self.stop_on_diverge))
        going = int((at < 0).sum())
        for r in new:
            self.log(frozen_line(int(r), self.names[r], int(at[r]), why[r], going))
        return at


def last_good(ckpt) -> Optional[int]:
    """The newest checkpoint's env step of ``ckpt`` (None: no checkpointer or none saved; -1: not known)."""
    return None if ckpt is None else ckpt.latest_step() if hasattr(ckpt, "latest_step") else -1


def poison_runs(options, num_runs: int) -> Optional[np.ndarray]:
    """The runs the NaN test hook poisons (``options.debug_nan_runs`` of a
    :class:`foda_jax.runner.options.RunOptions`; empty: all), or None when the hook is off;
    ConfigError for a run index outside ``[0, num_runs)``."""
    if options.debug_nan_at_step < 0:
        return None
    runs = np.asarray(options.debug_nan_runs or range(num_runs), np.int32)
    bad = [int(r) for r in runs if not 0 <= r < num_runs]
    if bad:
        raise ConfigError(f"--debug-nan-runs {bad[0]} is not a run of this program (0..{num_runs - 1})")
    return runs


def poison(state, runs: np.ndarray):
    """``state`` (run-stacked) with every stored reward of the runs ``runs`` [k] set to NaN."""
    data = state.replay.data
    reward = data.reward.at[jnp.asarray(runs)].set(jnp.nan)
    return state.replace(replay=state.replay.replace(data=data.replace(reward=reward)))
