"""What each method's deployed critic weight did over a run, from its logged metrics.

Every chunk's row of a run's CSV holds the mean, over the chunk's
iterations, of the logged updates' weight diagnostics (every update's, or
each iteration's last with ``--train-metrics last``;
``foda_jax.train.compute_weights``): FoDA's factor f
(quantiles ``f_q10``, ``f_median``, ``f_q90`` and its correlation with the
episode step, ``f_t_corr``), and for every method the weight w itself
(``ess``, the effective sample size as a fraction of the batch; ``w_max``)
and the critic loss. :func:`weight_summary` reduces each run to the median
of its chunk rows over a window of the run (``all``: every logged learning
chunk; ``late``: the chunks in the last quarter of the run's logged env
steps), then gives the median and range of those per-run medians over seeds.
"""
from __future__ import annotations

from typing import Dict, List, Sequence, Tuple

import numpy as np

# (column, what it is), in table order; a column a run never logged is left out
COLUMNS: Tuple[Tuple[str, str], ...] = (
    ("f_median", "median of FoDA's factor f"),
    ("f_q10", "10% quantile of f"),
    ("f_q90", "90% quantile of f"),
    ("f_t_corr", "correlation of f with the episode step"),
    ("ess", "effective sample size of w / batch"),
    ("w_max", "largest w in the batch"),
    ("critic_loss", "critic loss"),
)
WINDOWS = ("all", "late")


def _window(g, window: str):
    """The rows of one run's chunks in ``window`` (see the module docstring)."""
    if window == "all":
        return g
    lo, hi = g["env_steps"].min(), g["env_steps"].max()
    return g[g["env_steps"] >= lo + 0.75 * (hi - lo)]


def _factor_on(g) -> bool:
    """True if FoDA's factor differs from 1 in some logged row of ``g``."""
    cols = [c for c in ("f_q10", "f_median", "f_q90") if c in g]
    x = g[cols].to_numpy(dtype=float)
    x = x[np.isfinite(x)]
    return bool(x.size) and bool(np.any(x != 1.0))


def weight_summary(df, columns: Sequence[str] = tuple(c for c, _ in COLUMNS)) -> List[dict]:
    """Per (task, variant, window, column): median and range over seeds of the per-run medians.

    ``df``: rows of per-run CSVs (columns task, variant, seed, env_steps and
    the diagnostics). Only learning chunks count: rows whose ``critic_loss``
    is logged. FoDA's factor columns (``f_*``) are left out for a variant whose
    factor is 1 in every row (the factor switched off: in a program of several
    methods every run logs it). Returns dicts with keys task, variant, window, column, median,
    lo, hi, seeds, chunks (the smallest per-run number of rows used), in the
    order of appearance; a column with no finite value for a variant is skipped.
    """
    out: List[dict] = []
    if "critic_loss" not in df:
        return out
    learning = df[np.isfinite(df["critic_loss"].to_numpy(dtype=float))]
    for (task, variant), g in learning.groupby(["task", "variant"], sort=False):
        factor_on = _factor_on(g)
        for window in WINDOWS:
            runs = [_window(r.sort_values("env_steps"), window) for _, r in g.groupby("seed")]
            for col in columns:
                if col not in g or (col.startswith("f_") and not factor_on):
                    continue
                per_run = [np.nanmedian(r[col].to_numpy(dtype=float)) for r in runs
                           if np.isfinite(r[col].to_numpy(dtype=float)).any()]
                if not per_run:
                    continue
                x = np.asarray(per_run)
                out.append(dict(task=task, variant=variant, window=window, column=col,
                                median=float(np.median(x)), lo=float(x.min()), hi=float(x.max()),
                                seeds=len(x), chunks=min(len(r) for r in runs)))
    return out


def _fmt(x: float) -> str:
    """Three significant figures, as in the tables of docs/results.md."""
    return f"{x:.3g}"


def weights_markdown(rows: List[dict], variants: Sequence[str]) -> str:
    """One table per task and window: a row per diagnostic, a column per variant, each cell
    "median [lo, hi]" over seeds of the per-run medians (see :func:`weight_summary`)."""
    names = dict(COLUMNS)
    lines = ["Deployed critic weights, from the logged learning chunks: each run's median over "
             "the chunks in the window, then the median [range] of those over seeds. Windows: "
             "`all` (every learning chunk), `late` (the last quarter of the run's logged env steps).", ""]
    cells: Dict[tuple, str] = {(r["task"], r["window"], r["column"], r["variant"]):
                               f"{_fmt(r['median'])} [{_fmt(r['lo'])}, {_fmt(r['hi'])}]" for r in rows}
    for task in dict.fromkeys(r["task"] for r in rows):
        for window in WINDOWS:
            used = [v for v in variants if any(k[0] == task and k[1] == window and k[3] == v for k in cells)]
            cols = [c for c, _ in COLUMNS if any(k[:3] == (task, window, c) for k in cells)]
            if not used:
                continue
            seeds = {r["variant"]: r["seeds"] for r in rows if r["task"] == task and r["window"] == window}
            lines += [f"{task}, window `{window}`", "",
                      "| diagnostic | " + " | ".join(f"{v} ({seeds[v]})" for v in used) + " |",
                      "|---|" + "---|" * len(used)]
            for c in cols:
                lines.append(f"| {names[c]} (`{c}`) | "
                             + " | ".join(cells.get((task, window, c, v), "–") for v in used) + " |")
            lines.append("")
    return "\n".join(lines)
