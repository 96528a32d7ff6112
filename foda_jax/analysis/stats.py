"""Aggregate statistics over tasks and seeds: IQM, mean, performance profiles,
probability of improvement, all with stratified-bootstrap confidence intervals.

Scores come as a list with one 1-D array per task (the normalised final
scores of that task's runs, one per seed; tasks may have different numbers of
runs). Normalisation by fixed reference scores is in
:mod:`foda_jax.analysis.references`.

* :func:`iqm` is the interquartile mean of the pooled scores with rliable's
  convention (rliable calls ``scipy.stats.trim_mean(scores, 0.25, axis=None)``):
  with n pooled scores, ``k = floor(n / 4)`` scores are dropped at each end of
  the sorted list and the remaining ``n - 2k`` are averaged with equal weight.
  There is no fractional weighting of the boundary scores, so for n not a
  multiple of 4 slightly more than the middle 50% is averaged (n = 10 averages
  the middle 6); for n < 4 nothing is trimmed.
* :func:`mean_score` is the plain mean of the pooled scores.
* :func:`performance_profile` is, for each threshold tau, the fraction of runs
  scoring above tau, averaged over tasks (each task weighs the same; with equal
  run counts this is the fraction of all pooled runs).
* :func:`probability_of_improvement` is P(X > Y): per task, the fraction of
  (run of X, run of Y) pairs where X's score is higher, ties counting 1/2 (the
  Mann-Whitney U statistic over n m), averaged over the tasks.
* :func:`stratified_bootstrap_ci` resamples, independently within each task,
  that task's runs with replacement (same count), recomputes the statistic
  on the resample, and reports the percentile interval (linear interpolation
  between order statistics, ``numpy.percentile``'s default) of the
  replicates: rliable's ``StratifiedBootstrap`` with its default
  ``percentile`` method. :func:`poi_ci` resamples the two methods' runs
  independently, each within its tasks.
"""
from __future__ import annotations

import warnings
from typing import Callable, List, Sequence, Tuple

import numpy as np

Scores = Sequence[np.ndarray]  # one 1-D array of run scores per task


def trimmed_count(n: int, proportion: float = 0.25) -> int:
    """Scores dropped at EACH end of n sorted scores: floor(proportion * n) (scipy/rliable)."""
    if not 0.0 <= proportion < 0.5:
        raise ValueError(f"proportion must be in [0, 0.5), got {proportion}")
    return int(proportion * n)


def _checked_pool(scores, what: str) -> np.ndarray:
    """Pooled scores, refusing an empty or non-finite set."""
    x = _pool(scores)
    if x.size == 0:
        raise ValueError(f"{what} of no scores")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{what} needs finite scores")
    return x


def iqm(scores) -> float:
    """Interquartile mean of all given scores pooled (any shape, or a list of arrays).

    Sorts the n pooled scores, drops ``k = floor(n / 4)`` at each end and
    returns the plain mean of the rest, e.g. ``iqm(range(1, 9)) = mean(3, 4,
    5, 6) = 4.5``. NaN scores are not allowed.
    """
    x = _checked_pool(scores, "iqm")
    k = trimmed_count(x.size)
    return float(np.mean(np.sort(x)[k:x.size - k]))


def mean_score(scores) -> float:
    """Plain mean of all given scores pooled (any shape, or a list of per-task arrays)."""
    return float(np.mean(_checked_pool(scores, "mean")))


def _pool(scores) -> np.ndarray:
    """Flatten an array, a list of numbers or a list of per-task arrays into one float64 vector."""
    if isinstance(scores, np.ndarray):
        return scores.astype(np.float64).ravel()
    parts = [np.atleast_1d(np.asarray(s, np.float64)).ravel() for s in scores]
    return np.concatenate(parts) if parts else np.zeros(0)


def performance_profile(scores: Scores, taus) -> np.ndarray:
    """Fraction of runs with score > tau for each tau, averaged over tasks.

    ``scores``: one 1-D array per task; ``taus``: 1-D thresholds [T].
    Returns [T]: ``mean over tasks of mean over the task's runs of [score > tau]``.
    """
    taus = np.asarray(taus, np.float64)
    per_task = [np.mean(np.asarray(s, np.float64)[:, None] > taus[None, :], axis=0) for s in _tasks(scores)]
    return np.mean(per_task, axis=0)


def _tasks(scores: Scores) -> List[np.ndarray]:
    """The per-task score arrays, refusing no tasks or a task without runs."""
    if len(scores) == 0:
        raise ValueError("no tasks")
    for s in scores:
        if len(s) == 0:
            raise ValueError("every task needs at least one run")
    return [np.asarray(s, np.float64) for s in scores]


def pairwise_win_rate(x, y) -> float:
    """P(X > Y) on one task: fraction of (x_i, y_j) pairs with x_i > y_j, ties counting 1/2.

    ``x`` [n] and ``y`` [m] are the two methods' run scores on that task.
    """
    x, y = np.asarray(x, np.float64)[:, None], np.asarray(y, np.float64)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def probability_of_improvement(x_scores: Scores, y_scores: Scores) -> float:
    """P(X > Y) averaged over tasks; ``x_scores[i]`` and ``y_scores[i]`` are task i's runs."""
    if len(x_scores) != len(y_scores):
        raise ValueError(f"probability of improvement needs the same tasks, got {len(x_scores)} and {len(y_scores)}")
    xs, ys = _tasks(x_scores), _tasks(y_scores)
    return float(np.mean([pairwise_win_rate(a, b) for a, b in zip(xs, ys)]))


def stratified_resample(scores: Scores, rng: np.random.Generator) -> List[np.ndarray]:
    """One stratified bootstrap replicate: each task's runs drawn with replacement."""
    return [np.asarray(s)[rng.integers(0, len(s), len(s))] for s in scores]


def bootstrap_replicates(scores: Scores, statistic: Callable = iqm, reps: int = 2000,
                         seed: int = 0) -> np.ndarray:
    """``reps`` values of ``statistic`` over stratified resamples of ``scores`` ([reps, ...])."""
    _tasks(scores)
    rng = np.random.default_rng(seed)
    return np.array([statistic(stratified_resample(scores, rng)) for _ in range(reps)])


def percentile_interval(replicates: np.ndarray, confidence: float = 0.95) -> Tuple:
    """The (lower, upper) percentile interval of bootstrap replicates (linear interpolation).

    ``replicates`` [reps] gives two floats; [reps, T] gives two arrays [T].
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    a = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(np.asarray(replicates, np.float64), [a, 100.0 - a], axis=0)
    return (float(lo), float(hi)) if np.ndim(lo) == 0 else (lo, hi)


def stratified_bootstrap_ci(scores: Scores, statistic: Callable = iqm, reps: int = 2000,
                            confidence: float = 0.95, seed: int = 0) -> Tuple[float, float, float]:
    """(point estimate, CI low, CI high) of a scalar ``statistic`` by stratified bootstrap."""
    reps_ = bootstrap_replicates(scores, statistic, reps, seed)
    lo, hi = percentile_interval(reps_, confidence)
    return float(statistic(list(scores))), lo, hi


def profile_with_band(scores: Scores, taus, reps: int = 2000, confidence: float = 0.95,
                      seed: int = 0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Performance profile [T] at ``taus`` [T] and its stratified-bootstrap band (low [T], high [T])."""
    profile = performance_profile(scores, taus)
    replicates = bootstrap_replicates(scores, lambda s: performance_profile(s, taus), reps, seed)
    lo, hi = percentile_interval(replicates, confidence)
    return profile, lo, hi


def poi_ci(x_scores: Scores, y_scores: Scores, reps: int = 2000, confidence: float = 0.95,
           seed: int = 0) -> Tuple[float, float, float]:
    """(P(X > Y), CI low, CI high): X's and Y's runs resampled independently, each within its tasks."""
    xs, ys = _tasks(x_scores), _tasks(y_scores)
    point = probability_of_improvement(xs, ys)
    rng = np.random.default_rng(seed)
    replicates = [probability_of_improvement(stratified_resample(xs, rng), stratified_resample(ys, rng))
                  for _ in range(reps)]
    lo, hi = percentile_interval(np.array(replicates), confidence)
    return point, lo, hi


def seed_mean_band(values: np.ndarray, reps: int = 2000, confidence: float = 0.95,
                   seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Bootstrap percentile band of the mean over seeds of learning curves.

    ``values`` [T, n]: n seeds' metric at T evaluation steps (NaN where a seed
    has no evaluation). Whole seeds are resampled with replacement (same count)
    and the NaN-ignoring mean is recomputed per step. Returns (low [T], high [T]).
    """
    values = np.asarray(values, np.float64)
    n = values.shape[1]
    idx = np.random.default_rng(seed).integers(0, n, (reps, n))
    a = 100.0 * (1.0 - confidence) / 2.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a step that no resampled seed reached
        means = np.nanmean(values[:, idx], axis=2).T  # [reps, T]
        lo, hi = np.nanpercentile(means, [a, 100.0 - a], axis=0)
    return lo, hi
