"""Per-variant aggregates of normalised final scores: IQM, mean, performance
profiles and pairwise probabilities of improvement, each with a
stratified-bootstrap confidence interval.

A variant is one method, or one grid point of a method (``foda eta0=5``);
variants are never pooled with each other. ``final[task][variant]`` holds the
final scores of that variant's runs on the task (one per seed).
"""
from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from foda_jax.analysis import stats
from foda_jax.analysis.references import Reference, normalise, reference_for

Final = Dict[str, Dict[str, np.ndarray]]  # {task: {variant: final scores [seeds]}}
MIN_SEEDS = 5


def normalise_final(final: Final, metric: str,
                    refs: Optional[Dict[str, Reference]] = None) -> Tuple[Final, Dict[str, Reference]]:
    """Normalise every run's final score by its task's fixed (random, reference) pair.

    Returns (the normalised ``{task: {variant: scores}}``, ``{task: Reference used}``);
    raises ValueError naming the first task without a pair.
    """
    used = {t: reference_for(t, metric, refs) for t in final}
    normed = {t: {v: normalise(s, used[t]) for v, s in by_variant.items()} for t, by_variant in final.items()}
    return normed, used


def per_variant(final: Final, variant: str) -> Tuple[List[str], List[np.ndarray]]:
    """(tasks, one score array per task) of the tasks where ``variant`` has runs."""
    tasks = [t for t in final if len(final[t].get(variant, ()))]
    return tasks, [np.asarray(final[t][variant], np.float64) for t in tasks]


def few_seed_warnings(final: Final, variants: Sequence[str], minimum: int = MIN_SEEDS) -> List[str]:
    """One line per variant that has fewer than ``minimum`` seeds on some task."""
    out = []
    for v in variants:
        short = [f"{t} ({len(final[t][v])})" for t in final if 0 < len(final[t].get(v, ())) < minimum]
        if short:
            out.append(f"warning: {v} has fewer than {minimum} seeds on {', '.join(short)}; "
                       "its confidence intervals rest on very few runs")
    return out


def aggregate(normed: Final, variants: Sequence[str], reps: int = 2000, confidence: float = 0.95,
              seed: int = 0) -> Dict[str, dict]:
    """IQM and mean with stratified-bootstrap CIs per variant over its tasks and seeds.

    Returns ``{variant: {"iqm", "ci_low", "ci_high", "mean", "mean_ci_low",
    "mean_ci_high", "runs", "tasks"}}`` (variants without runs left out).
    """
    out = {}
    for v in variants:
        tasks, scores = per_variant(normed, v)
        if not tasks:
            continue
        est, lo, hi = stats.stratified_bootstrap_ci(scores, stats.iqm, reps, confidence, seed)
        mean, mlo, mhi = stats.stratified_bootstrap_ci(scores, stats.mean_score, reps, confidence, seed)
        out[v] = {"iqm": est, "ci_low": lo, "ci_high": hi, "mean": mean, "mean_ci_low": mlo,
                  "mean_ci_high": mhi, "runs": int(sum(len(s) for s in scores)), "tasks": len(tasks)}
    return out


def tau_grid(normed: Final, points: int = 101) -> np.ndarray:
    """Thresholds [points] from min(0, lowest score) to max(1, highest score)."""
    pooled = np.concatenate([np.ravel(s) for by_v in normed.values() for s in by_v.values()] or [np.zeros(1)])
    return np.linspace(min(0.0, float(pooled.min())), max(1.0, float(pooled.max())), points)


def profiles(normed: Final, variants: Sequence[str], taus, reps: int = 2000, confidence: float = 0.95,
             seed: int = 0) -> Dict[str, dict]:
    """Performance profile per variant at ``taus`` [T] with its bootstrap band.

    Returns ``{variant: {"profile" [T], "low" [T], "high" [T], "runs", "tasks"}}`` as lists.
    """
    out = {}
    for v in variants:
        tasks, scores = per_variant(normed, v)
        if tasks:
            prof, lo, hi = stats.profile_with_band(scores, taus, reps, confidence, seed)
            out[v] = {"profile": prof.tolist(), "low": lo.tolist(), "high": hi.tolist(),
                      "runs": int(sum(len(s) for s in scores)), "tasks": len(tasks)}
    return out


def improvement_pairs(normed: Final, variants: Sequence[str], reps: int = 2000, confidence: float = 0.95,
                      seed: int = 0) -> List[dict]:
    """P(X > Y) with its CI for every pair of variants, X before Y in ``variants``,
    over the tasks both ran. P(Y > X) is 1 - P(X > Y) (ties count 1/2 each way).

    Returns a list of ``{"x", "y", "poi", "ci_low", "ci_high", "tasks"}`` (pairs
    without a common task left out).
    """
    out = []
    for i, x in enumerate(variants):
        for y in variants[i + 1:]:
            common = [t for t in normed if len(normed[t].get(x, ())) and len(normed[t].get(y, ()))]
            if not common:
                continue
            p, lo, hi = stats.poi_ci([normed[t][x] for t in common], [normed[t][y] for t in common],
                                     reps, confidence, seed)
            out.append({"x": x, "y": y, "poi": p, "ci_low": lo, "ci_high": hi, "tasks": len(common)})
    return out
