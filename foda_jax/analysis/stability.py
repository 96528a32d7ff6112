"""Collapses: how far each run's evaluations fell below its own best, and its weights meanwhile.

A run can lose its policy for an evaluation or two and recover; final
scores and mean curves hide that. For every run this looks at its
evaluations in the second half of its evaluated span (steps above the
midpoint of its first and last evaluation):

* ``lowest``: the lowest of those evaluations;
* ``drops``: how many of them fall below ``frac`` (default 0.5) of the best
  evaluation the run had reached up to and including that step, both on
  the task's reference-normalised scale (``foda_jax.analysis.references``:
  0 = random, 1 = reference), so that a task with negative returns
  (pendulum) is judged as one with positive returns; a task without a
  reference is judged on its raw returns, and the table says so.

and at its logged learning chunks in the same half (each row the mean over
the chunk's logged updates, ``foda_jax.analysis.weights``): the largest
``w_max`` and the smallest ``ess`` of any chunk. :func:`stability_summary`
reduces the runs of each (task, variant); :func:`stability_markdown` writes
the table ``foda-plot`` saves as ``stability.md``. A window of env
steps (lo, hi] can replace the second half, e.g. to compare two folders
over the span both ran:
``python -m experiments.diagnostics.stability RESULTS_DIR --from 500000 --to 1000000``.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import numpy as np

from foda_jax.analysis.references import normaliser


Window = Optional[Tuple[float, float]]


def _in(steps: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (steps > lo) & (steps <= hi)


def run_drops(steps, values, frac: float = 0.5, window: Window = None) -> tuple:
    """(lowest, drops) of one run's evaluations ``values`` [E] at increasing ``steps`` [E]
    over the second half of its span, or over ``window`` = (lo, hi] in env steps if given
    (the best so far still counts every earlier evaluation); (nan, 0) with none in it."""
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    if steps.shape != values.shape or steps.ndim != 1:
        raise ValueError(f"steps and values must be equal-length 1-D arrays, got {steps.shape}, {values.shape}")
    if not len(steps):
        return float("nan"), 0
    best = np.maximum.accumulate(values)
    if window is not None:
        half = _in(steps, *window)
    else:
        half = steps > (steps[0] + steps[-1]) / 2 if len(steps) > 1 else np.ones(1, bool)
    if not half.any():
        return float("nan"), 0
    low = values[half] < frac * best[half]
    return float(values[half].min()), int(low.sum())


def _extreme(chunks, col: str, lo: float, hi: float, pick) -> float:
    """``pick`` (np.max or np.min) of a run's finite ``col`` over its chunks in (lo, hi]; nan if none."""
    if col not in chunks:
        return float("nan")
    x = chunks.loc[_in(chunks["env_steps"].to_numpy(dtype=float), lo, hi), col].to_numpy(dtype=float)
    x = x[np.isfinite(x)]
    return float(pick(x)) if x.size else float("nan")


def stability_summary(df, metric: str = "eval_return", frac: float = 0.5, window: Window = None) -> List[dict]:
    """Per (task, variant): runs, runs with a drop, drops, the lowest evaluation (min and
    median over runs), and over the same span of each run (its second half, or ``window``)
    the largest chunk ``w_max`` and the smallest chunk ``ess`` (max / min and median over
    runs). ``df``: rows of per-run CSVs."""
    out: List[dict] = []
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))]
    scale = {t: normaliser(t, metric) for t in d["task"].unique()}
    learning = df[np.isfinite(df["critic_loss"].to_numpy(dtype=float))] if "critic_loss" in df else df.iloc[:0]
    chunks = {k: c for k, c in learning.groupby(["task", "variant", "seed"])}
    for (task, variant), g in d.groupby(["task", "variant"], sort=False):
        lows, drops, wmax, ess = [], [], [], []
        norm, normalised = scale[task]
        for s, r in g.sort_values("env_steps").groupby("seed"):
            _, n = run_drops(r["env_steps"], norm(r[metric].to_numpy(dtype=float)), frac, window)
            low, _ = run_drops(r["env_steps"], r[metric], frac, window)
            lows.append(low)
            drops.append(n)
            lo, hi = window or ((r["env_steps"].iloc[0] + r["env_steps"].iloc[-1]) / 2, np.inf)
            ch = chunks.get((task, variant, s), learning.iloc[:0])
            wmax.append(_extreme(ch, "w_max", lo, hi, np.max))
            ess.append(_extreme(ch, "ess", lo, hi, np.min))
        wmax, ess = np.asarray(wmax), np.asarray(ess)
        out.append(dict(task=task, variant=variant, normalised=normalised, runs=len(lows), runs_dropped=int(np.sum(np.asarray(drops) > 0)),
                        drops=int(np.sum(drops)), lowest=_nan_or(np.nanmin, lows),
                        lowest_median=_nan_or(np.nanmedian, lows),
                        w_max=_nan_or(np.nanmax, wmax), w_max_median=_nan_or(np.nanmedian, wmax),
                        ess_min=_nan_or(np.nanmin, ess), ess_median=_nan_or(np.nanmedian, ess)))
    return out


def _nan_or(f, x) -> float:
    """``f`` (a nan-ignoring reduction) of ``x``, or nan where no value is finite."""
    x = np.asarray(x, dtype=float)
    return float(f(x)) if np.isfinite(x).any() else float("nan")


def _g(x: float) -> str:
    return "–" if not np.isfinite(x) else f"{x:.3g}"


def stability_markdown(rows: List[dict], variants: Sequence[str], metric: str = "eval_return",
                       frac: float = 0.5, window: Window = None) -> str:
    """The rows of :func:`stability_summary` as one markdown table per task, variants in order."""
    span = (f"env steps in ({window[0]:,.0f}, {window[1]:,.0f}]" if window is not None
            else "the second half of each run's evaluated span")
    lines = [f"Collapses of `{metric}` over {span}: a drop is an "
             f"evaluation below {frac:g} x the run's best so far, on the task's reference-normalised "
             "scale (0 = random, 1 = reference; the lowest evaluation is shown in raw returns). Weights over the same span, from the "
             "learning chunks' rows (each the mean over the chunk's logged updates): the largest `w_max` "
             "and the smallest `ess` of any chunk.", ""]
    for task in dict.fromkeys(r["task"] for r in rows):
        by = {r["variant"]: r for r in rows if r["task"] == task}
        raw = "" if all(r.get("normalised", True) for r in by.values()) else " (no reference: drops judged on raw returns)"
        lines += [task + raw, "", "| variant | runs | runs with a drop | drops | lowest evaluation: min (median over runs) "
                  "| largest chunk `w_max`: max (median) | smallest chunk `ess`: min (median) |",
                  "|---|---|---|---|---|---|---|"]
        for v in [v for v in variants if v in by]:
            r = by[v]
            lines.append(f"| {v} | {r['runs']} | {r['runs_dropped']} | {r['drops']} | {_g(r['lowest'])} "
                         f"({_g(r['lowest_median'])}) | {_g(r['w_max'])} ({_g(r['w_max_median'])}) "
                         f"| {_g(r['ess_min'])} ({_g(r['ess_median'])}) |")
        lines.append("")
    return "\n".join(lines)
