"""The figures of a results directory: learning curves, IQM/mean intervals,
performance profiles, probabilities of improvement (matplotlib, Agg backend)."""
from __future__ import annotations

import math
from typing import Dict, List

import numpy as np

from foda_jax.analysis.tables import YLABEL

# One fixed colour per method, FoDA highlighted (the paper's figures do the same).
COLORS = {"foda": "#d62728", "foda-c": "#bcbd22", "foda-v": "#17becf", "foda-lr": "#e377c2", "lfiw": "#1f77b4",
          "sac": "#2ca02c", "remert": "#9467bd", "remern": "#ff7f0e", "per": "#8c564b"}
ORDER = ("foda", "foda-c", "foda-v", "foda-lr", "lfiw", "sac", "remert", "remern", "per")
NORMALISED = "normalised final score"


def _pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def colors_for(variants: List[str]) -> Dict[str, str]:
    """A colour per variant: the method's fixed colour, else a viridis ramp (e.g. eta0 sweeps)."""
    import matplotlib

    other = [v for v in variants if v not in COLORS]
    ramp = matplotlib.colormaps["viridis"](np.linspace(0.1, 0.85, max(len(other), 1)))
    out = {v: COLORS[v] for v in variants if v in COLORS}
    out.update({v: matplotlib.colors.to_hex(ramp[i]) for i, v in enumerate(other)})
    return out


def format_steps(x: float, pos=None) -> str:
    """Tick label of an env-step count: 0, 500, 200k, 1.5M (a matplotlib FuncFormatter function)."""
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g}{suffix}"
    return f"{x:.3g}"


def _save(fig, path: str) -> str:
    fig.savefig(path, dpi=120, bbox_inches="tight")  # long legends and labels stay inside the image
    _pyplot().close(fig)
    return path


def plot_curves(cur, tasks: List[str], variants: List[str], metric: str, band: str, path: str) -> str:
    """Learning curves, one panel per task (3 per row): the mean line and ``band`` per variant.

    ``cur`` is :func:`foda_jax.analysis.plot.curves`' output; ``band`` names
    the band in the title (e.g. "mean ± 1 std over seeds"); the legend gives
    each variant's seed counts.
    """
    from matplotlib.ticker import FuncFormatter

    plt = _pyplot()
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows + 0.9), squeeze=False)
    colors = colors_for(variants)
    seeds = {v: sorted({cur[t][v][4] for t in tasks if v in cur.get(t, {})}) for v in variants}
    for ax, task in zip(axes.flat, tasks):
        for v in variants:
            if v in cur.get(task, {}):
                x, mean, lo, hi, _ = cur[task][v]
                ax.plot(x, mean, color=colors[v], lw=1.6)
                ax.fill_between(x, lo, hi, color=colors[v], alpha=0.2, lw=0)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel(YLABEL.get(metric, metric))
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    fig.suptitle(f"Evaluation {YLABEL.get(metric, metric)}: {band}")
    labels = [f"{v} ({'/'.join(map(str, seeds[v]))} seeds)" for v in variants if seeds[v]]
    handles = [plt.Line2D([], [], color=colors[v], lw=2) for v in variants if seeds[v]]
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), frameon=False)
    fig.tight_layout(rect=(0, 0.5 / (3.2 * rows + 0.9) * math.ceil(len(labels) / 4), 1, 1))
    return _save(fig, path)


def plot_aggregates(agg: Dict[str, dict], variants: List[str], path: str) -> str:
    """Two interval panels (IQM, mean) of the normalised final scores per variant, rliable's style.

    Bars are the 95% stratified-bootstrap CIs, ticks the point estimates; the
    y labels give each variant's run and task counts.
    """
    plt = _pyplot()
    vs = [v for v in variants if v in agg]
    colors = colors_for(variants)
    fig, axes = plt.subplots(1, 2, figsize=(8.5, 0.5 * len(vs) + 1.5), sharey=True)
    for ax, (key, lo_key, hi_key, title) in zip(axes, (("iqm", "ci_low", "ci_high", "IQM"),
                                                       ("mean", "mean_ci_low", "mean_ci_high", "Mean"))):
        for i, v in enumerate(vs):
            a = agg[v]
            ax.barh(i, a[hi_key] - a[lo_key], left=a[lo_key], height=0.6, color=colors[v], alpha=0.35)
            ax.plot([a[key]] * 2, [i - 0.3, i + 0.3], color=colors[v], lw=2.5)
        ax.set_title(title)
        ax.set_xlabel(NORMALISED)
        ax.grid(axis="x", alpha=0.3)
    axes[0].set_yticks(range(len(vs)), [f"{v} ({agg[v]['runs']} runs, {agg[v]['tasks']} tasks)" for v in vs])
    axes[0].invert_yaxis()
    fig.suptitle("Aggregates with 95% stratified bootstrap CIs")
    fig.tight_layout()
    return _save(fig, path)


def plot_profiles(taus, prof: Dict[str, dict], variants: List[str], path: str) -> str:
    """Performance profiles: fraction of runs with normalised final score > tau, 95% CI bands."""
    plt = _pyplot()
    colors = colors_for(variants)
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for v in variants:
        if v in prof:
            p = prof[v]
            ax.plot(taus, p["profile"], color=colors[v], lw=1.8, label=f"{v} ({p['runs']} runs)")
            ax.fill_between(taus, p["low"], p["high"], color=colors[v], alpha=0.2, lw=0)
    ax.set_xlabel(f"{NORMALISED} tau")
    ax.set_ylabel("fraction of runs with score > tau")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Performance profiles (95% stratified bootstrap CI)")
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_poi(pairs: List[dict], variants: List[str], path: str) -> str:
    """P(X > Y) with its 95% CI for each pair of variants, one row per pair, 0.5 marked."""
    plt = _pyplot()
    colors = colors_for(variants)
    fig, ax = plt.subplots(figsize=(5.5, 0.45 * len(pairs) + 1.4))
    for i, p in enumerate(pairs):
        ax.barh(i, p["ci_high"] - p["ci_low"], left=p["ci_low"], height=0.6, color=colors[p["x"]], alpha=0.35)
        ax.plot([p["poi"]] * 2, [i - 0.3, i + 0.3], color=colors[p["x"]], lw=2.5)
    ax.axvline(0.5, color="grey", lw=1, ls="--")
    ax.set_yticks(range(len(pairs)), [f"P({p['x']} > {p['y']})" for p in pairs])
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_xlabel("probability of improvement")
    ax.set_title("Probability of improvement (95% stratified bootstrap CI)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)
