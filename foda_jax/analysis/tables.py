"""Markdown tables of a results directory: final scores, aggregates, probabilities of improvement."""
from __future__ import annotations

from typing import Dict, List

import numpy as np

from foda_jax.analysis.references import Reference

YLABEL = {"eval_return": "episode return", "eval_success": "success rate"}


def fmt_mean_std(x) -> str:
    """"mean ± std" with decimals suited to the magnitude (returns ~1000s or success rates)."""
    m, s = float(np.mean(x)), float(np.std(x))
    big = max(abs(m), s)
    d = 0 if big >= 100 else 1 if big >= 10 else 2 if big >= 1 else 3
    return f"{m:.{d}f} ± {s:.{d}f}"


TITLES = {"final": "Final {} (last evaluation; mean ± std over seeds, n seeds)",
          "auc": "Area under the curve of the {} (trapezoid mean over env steps up to the task's env steps; "
                 "mean ± std over seeds, n seeds)"}


def final_markdown(final, steps: Dict[str, int], tasks: List[str], variants: List[str], metric: str,
                   what: str = "final") -> str:
    """Markdown table: one row per task, "mean ± std (n)" of the per-run scores per variant
    (``what``: "final" for last evaluations, "auc" for curve areas, which sets the title)."""
    lines = [TITLES[what].format(YLABEL.get(metric, metric)), "",
             "| task | env steps | " + " | ".join(variants) + " |",
             "|---|---|" + "---|" * len(variants)]
    for t in tasks:
        cells = []
        for v in variants:
            s = final.get(t, {}).get(v)
            cells.append("–" if s is None or not len(s) else f"{fmt_mean_std(s)} ({len(s)})")
        lines.append(f"| {t} | {steps.get(t, '')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def references_markdown(used: Dict[str, Reference], metric: str) -> str:
    """The normalisation of each task: score = (x - random) / (reference - random), with sources."""
    lines = [f"Normalised score = (final {YLABEL.get(metric, metric)} - random) / (reference - random):", "",
             "| task | random | reference | source |", "|---|---|---|---|"]
    lines += [f"| {t} | {r.random:g} | {r.reference:g} | {r.source} |" for t, r in used.items()]
    return "\n".join(lines) + "\n"


def aggregate_markdown(agg: Dict[str, dict], variants: List[str], metric: str, reps: int,
                       used: Dict[str, Reference]) -> str:
    """Markdown table of the IQM and mean with their stratified-bootstrap CIs per variant."""
    lines = [f"Aggregate IQM and mean of the normalised final {YLABEL.get(metric, metric)}, "
             f"95% stratified-bootstrap CIs ({reps} replicates); each variant on its own runs", "",
             "| method | IQM | 95% CI | mean | 95% CI | runs | tasks |", "|---|---|---|---|---|---|---|"]
    for v in variants:
        if v in agg:
            a = agg[v]
            lines.append(f"| {v} | {a['iqm']:.3f} | [{a['ci_low']:.3f}, {a['ci_high']:.3f}] | {a['mean']:.3f} | "
                         f"[{a['mean_ci_low']:.3f}, {a['mean_ci_high']:.3f}] | {a['runs']} | {a['tasks']} |")
    return "\n".join(lines) + "\n\n" + references_markdown(used, metric)


def poi_markdown(pairs: List[dict], variants: List[str], metric: str, reps: int, what: str = "final") -> str:
    """Matrix of P(row > column) with 95% CIs, from the pairs of :func:`aggregate.improvement_pairs`
    (``what`` names the per-run score in the title: "final", or "area under the curve of the")."""
    cell = {}
    for p in pairs:
        cell[p["x"], p["y"]] = f"{p['poi']:.2f} [{p['ci_low']:.2f}, {p['ci_high']:.2f}]"
        cell[p["y"], p["x"]] = f"{1 - p['poi']:.2f} [{1 - p['ci_high']:.2f}, {1 - p['ci_low']:.2f}]"
    lines = [f"Probability of improvement P(row > column) of the normalised {what} {YLABEL.get(metric, metric)}: "
             "per task the fraction of (row run, column run) pairs where the row's run scores higher, ties "
             f"1/2, averaged over the tasks both ran; 95% stratified-bootstrap CIs ({reps} replicates)", "",
             "| P(row > column) | " + " | ".join(variants) + " |", "|---|" + "---|" * len(variants)]
    for x in variants:
        lines.append(f"| {x} | " + " | ".join("–" if x == y else cell.get((x, y), "–") for y in variants) + " |")
    return "\n".join(lines) + "\n"
