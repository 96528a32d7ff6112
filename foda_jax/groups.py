"""The console's view of a program: one mean per group (a method at one grid point), never one over all.

A program may hold SAC and FoDA runs (and several eta0 or T values) side by
side; their runs' eval returns are summarised per group
(:func:`foda_jax.runnames.group_name`: ``sac``, ``foda-eta0_10``, ...), in
the order the groups first appear, and the text learning curve draws one
series per group.
"""
from __future__ import annotations

import warnings
from typing import Dict, List, Mapping, Sequence, Tuple

import numpy as np

from foda_jax import runnames

MARKERS = "*o+x#@%&"


def group_names(labels: Sequence[Mapping[str, object]]) -> List[str]:
    """The group of every run: its name without the seed."""
    return [runnames.group_name(lab, labels) for lab in labels]


def group_stats(labels: Sequence[Mapping[str, object]], values: Sequence[float]) -> List[Tuple[str, float, float, int]]:
    """(group, mean, std, runs) of ``values`` [R] per group, in order of first appearance (NaNs left out)."""
    names = group_names(labels)
    values = np.asarray(values, float).reshape(-1)
    out = []
    for g in dict.fromkeys(names):
        v = values[[i for i, n in enumerate(names) if n == g]]
        v = v[np.isfinite(v)]
        out.append((g, float(np.mean(v)) if v.size else float("nan"),
                    float(np.std(v)) if v.size else float("nan"), int(v.size)))
    return out


def eval_line(env_steps: int, labels, evals, metric: str = "eval_return") -> str:
    """One console line: ``metric``'s mean +- std over each group's runs at ``env_steps``."""
    parts = [f"{g} {m:.2f} +- {s:.2f} ({n} run{'s' if n != 1 else ''})"
             for g, m, s, n in group_stats(labels, evals)]
    return f"env_steps {env_steps:>9d}  {metric}  " + " | ".join(parts)


def group_means(labels, evals) -> Dict[str, float]:
    """group -> mean of ``evals`` [R] over the group's runs."""
    return {g: m for g, m, _, _ in group_stats(labels, evals)}


def ascii_curves(xs: Sequence[int], series: Mapping[str, Sequence[float]], width: int = 60,
                 height: int = 12) -> str:
    """A small text plot of each series (group -> ys, one y per x) against xs, one marker per group."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ys = {g: np.asarray(v, float) for g, v in series.items()}
        every = np.concatenate([v for v in ys.values()]) if ys else np.zeros(0)
    if every.size == 0 or not np.isfinite(every).any():
        return "(no evaluations)"
    lo, hi = np.nanmin(every), np.nanmax(every)
    hi = hi if hi > lo else lo + 1.0
    cols = np.linspace(0, len(xs) - 1, min(width, len(xs))).round().astype(int)
    grid = [[" "] * len(cols) for _ in range(height)]
    marks = [MARKERS[i % len(MARKERS)] for i in range(len(ys))]
    for (g, v), mark in zip(ys.items(), marks):
        for c, i in enumerate(cols):
            if i < len(v) and np.isfinite(v[i]):
                grid[height - 1 - int(round((v[i] - lo) / (hi - lo) * (height - 1)))][c] = mark
    lines = [f"{hi:10.1f} |" + "".join(grid[0])]
    lines += ["           |" + "".join(row) for row in grid[1:-1]]
    lines += [f"{lo:10.1f} |" + "".join(grid[-1]), "           +" + "-" * len(cols),
              f"            env steps {xs[0]} .. {xs[-1]}"]
    lines.append("            " + "  ".join(f"{m} {g}" for g, m in zip(ys, marks)))
    return "\n".join(lines)
