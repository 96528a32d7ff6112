"""Aggregate statistics over tasks and seeds: normalisation, IQM, stratified bootstrap.

Scores come as a list with one 1-D array per task (the final scores of that
task's runs, one per seed; tasks may have different numbers of runs).

* :func:`normalize_minmax` maps each task's scores to [0, 1] by the minimum
  and maximum over *all* runs of that task (every method, every seed), or by
  a given ``(low, high)`` reference per task.
* :func:`iqm` is the interquartile mean of the pooled scores with rliable's
  convention (rliable calls ``scipy.stats.trim_mean(scores, 0.25, axis=None)``):
  with n pooled scores, ``k = floor(n / 4)`` scores are dropped at each end of
  the sorted list and the remaining ``n - 2k`` are averaged with equal weight.
  There is no fractional weighting of the boundary scores, so for n not a
  multiple of 4 slightly more than the middle 50% is averaged (n = 10 averages
  the middle 6); for n < 4 nothing is trimmed.
* :func:`stratified_bootstrap_ci` resamples, independently within each task,
  that task's runs with replacement (same count), recomputes the statistic
  on the pooled resample, and reports the percentile interval (linear
  interpolation between order statistics, ``numpy.percentile``'s default) of
  the replicates: rliable's ``StratifiedBootstrap`` with its default
  ``percentile`` method.
"""
from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

Scores = Sequence[np.ndarray]  # one 1-D array of run scores per task


def trimmed_count(n: int, proportion: float = 0.25) -> int:
    """Scores dropped at EACH end of n sorted scores: floor(proportion * n) (scipy/rliable)."""
    if not 0.0 <= proportion < 0.5:
        raise ValueError(f"proportion must be in [0, 0.5), got {proportion}")
    return int(proportion * n)


def iqm(scores) -> float:
    """Interquartile mean of all given scores pooled (any shape, or a list of arrays).

    Sorts the n pooled scores, drops ``k = floor(n / 4)`` at each end and
    returns the plain mean of the rest, e.g. ``iqm(range(1, 9)) = mean(3, 4,
    5, 6) = 4.5``. NaN scores are not allowed.
    """
    x = _pool(scores)
    if x.size == 0:
        raise ValueError("iqm of no scores")
    if not np.all(np.isfinite(x)):
        raise ValueError("iqm needs finite scores")
    k = trimmed_count(x.size)
    return float(np.mean(np.sort(x)[k:x.size - k]))


def _pool(scores) -> np.ndarray:
    """Flatten an array, a list of numbers or a list of per-task arrays into one float64 vector."""
    if isinstance(scores, np.ndarray):
        return scores.astype(np.float64).ravel()
    parts = [np.atleast_1d(np.asarray(s, np.float64)).ravel() for s in scores]
    return np.concatenate(parts) if parts else np.zeros(0)


def normalize_minmax(scores: Scores, refs: Optional[Sequence[Tuple[float, float]]] = None) -> List[np.ndarray]:
    """Per-task normalisation to (score - low) / (high - low).

    ``low, high`` are the task's minimum and maximum over all its runs unless
    ``refs`` gives them (one pair per task). A task whose runs all scored the
    same (high == low) maps to 0.
    """
    out = []
    for i, s in enumerate(scores):
        s = np.asarray(s, np.float64)
        lo, hi = (float(np.min(s)), float(np.max(s))) if refs is None else map(float, refs[i])
        out.append((s - lo) / (hi - lo) if hi > lo else np.zeros_like(s))
    return out


def stratified_resample(scores: Scores, rng: np.random.Generator) -> List[np.ndarray]:
    """One stratified bootstrap replicate: each task's runs drawn with replacement."""
    return [np.asarray(s)[rng.integers(0, len(s), len(s))] for s in scores]


def bootstrap_replicates(scores: Scores, statistic: Callable = iqm, reps: int = 2000,
                         seed: int = 0) -> np.ndarray:
    """``reps`` values of ``statistic`` over stratified resamples of ``scores``."""
    for s in scores:
        if len(s) == 0:
            raise ValueError("every task needs at least one run")
    rng = np.random.default_rng(seed)
    return np.array([statistic(stratified_resample(scores, rng)) for _ in range(reps)])


def percentile_interval(replicates: np.ndarray, confidence: float = 0.95) -> Tuple[float, float]:
    """The (lower, upper) percentile interval of bootstrap replicates (linear interpolation)."""
    a = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(np.asarray(replicates, np.float64), [a, 100.0 - a])
    return float(lo), float(hi)


def stratified_bootstrap_ci(scores: Scores, statistic: Callable = iqm, reps: int = 2000,
                            confidence: float = 0.95, seed: int = 0) -> Tuple[float, float, float]:
    """(point estimate, CI low, CI high) of ``statistic`` by stratified bootstrap."""
    reps_ = bootstrap_replicates(scores, statistic, reps, seed)
    lo, hi = percentile_interval(reps_, confidence)
    return float(statistic(list(scores))), lo, hi


def aggregate(final: Dict[str, Dict[str, np.ndarray]],
              refs: Optional[Dict[str, Tuple[float, float]]] = None,
              reps: int = 2000, confidence: float = 0.95, seed: int = 0) -> Dict[str, dict]:
    """IQM with stratified bootstrap CI per method, across tasks and seeds.

    ``final[task][method]`` holds that method's final scores on the task (one
    per seed). Scores are normalised per task over every method's runs (or by
    ``refs[task]``), then for each method the normalised scores of all tasks
    are pooled. Returns ``{method: {"iqm", "ci_low", "ci_high", "runs", "tasks"}}``.
    """
    tasks = sorted(final)
    methods = sorted({m for t in tasks for m in final[t]})
    normed: Dict[str, Dict[str, np.ndarray]] = {}
    for t in tasks:
        if refs is not None and t in refs:
            lo, hi = refs[t]
        else:
            pooled = _pool(list(final[t].values()))
            lo, hi = float(np.min(pooled)), float(np.max(pooled))
        normed[t] = {m: normalize_minmax([s], [(lo, hi)])[0] for m, s in final[t].items()}
    out = {}
    for m in methods:
        per_task = [normed[t][m] for t in tasks if m in normed[t] and len(normed[t][m])]
        if not per_task:
            continue
        est, lo, hi = stratified_bootstrap_ci(per_task, iqm, reps, confidence, seed)
        out[m] = {"iqm": est, "ci_low": lo, "ci_high": hi,
                  "runs": int(sum(len(p) for p in per_task)), "tasks": len(per_task)}
    return out
