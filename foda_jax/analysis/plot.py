"""Re-draw every figure and table of a results directory from its CSVs.

``python -m experiments.plot RESULTS_DIR [MORE_DIRS ...] [--metric eval_return] [--reps 2000]``

Reads the per-run CSVs ``RESULTS_DIR/<task>/<variant>_seed<k>.csv`` written
by ``experiments.compare`` / ``experiments.sensitivity`` and writes:

* ``all_runs.csv``: every row of every run (long format, ``task`` column);
* ``learning_curves.png``: one panel per task, the mean over seeds of the
  evaluation metric with a +-1 standard-deviation band, one colour per method
  (MetaWorld: success rate; ``learning_curves_return.png`` has the returns);
* ``final_scores.md``: mean +- std over seeds of each run's last evaluation;
* ``iqm.md``, ``iqm.json``, ``iqm.png``: the interquartile mean across tasks and
  seeds of per-task normalised final scores, with stratified-bootstrap 95%
  confidence intervals (``experiments.stats``; returns are min-max
  normalised over all runs of the task, success rates are used as they are).

Standard deviations are population ones (numpy's default, ddof = 0).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from experiments import stats

# One fixed colour per method, FoDA highlighted (the paper's figures do the same).
COLORS = {"foda": "#d62728", "lfiw": "#1f77b4", "sac": "#2ca02c", "remert": "#9467bd",
          "remern": "#ff7f0e", "per": "#8c564b"}
ORDER = ("foda", "lfiw", "sac", "remert", "remern", "per")
YLABEL = {"eval_return": "episode return", "eval_success": "success rate"}


def load_runs(results_dir: str, more_dirs: Sequence[str] = ()):
    """All per-run CSVs under ``results_dir`` (and ``more_dirs``) as one DataFrame (task column included)."""
    import pandas as pd

    files = [f for d in (results_dir, *more_dirs) for f in sorted(glob.glob(os.path.join(d, "*", "*_seed*.csv")))]
    if not files:
        raise FileNotFoundError(f"no per-run CSVs (<task>/<method>_seed<k>.csv) under {results_dir}")
    df = pd.concat([pd.read_csv(f) for f in files], ignore_index=True)
    return df.drop_duplicates(subset=["task", "variant", "seed", "env_steps"], keep="first")


def _manifest(results_dir: str) -> dict:
    path = os.path.join(results_dir, "manifest.json")
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def variant_order(variants, manifest: Optional[dict] = None) -> List[str]:
    """Variants in the manifest's order, else the paper's method order, then the rest sorted."""
    known = list((manifest or {}).get("variants", []))
    rank = {v: i for i, v in enumerate(known)}
    key = lambda v: (rank.get(v, len(known)), ORDER.index(v) if v in ORDER else len(ORDER), v)  # noqa: E731
    return sorted(set(variants), key=key)


def colors_for(variants: List[str]) -> Dict[str, str]:
    """A colour per variant: the method's fixed colour, else a viridis ramp (e.g. eta0 sweeps)."""
    import matplotlib

    other = [v for v in variants if v not in COLORS]
    ramp = matplotlib.colormaps["viridis"](np.linspace(0.1, 0.85, max(len(other), 1)))
    out = {v: COLORS[v] for v in variants if v in COLORS}
    out.update({v: matplotlib.colors.to_hex(ramp[i]) for i, v in enumerate(other)})
    return out


def has_metric(df, metric: str) -> bool:
    """True if ``metric`` is a column with at least one finite value."""
    return metric in df and np.isfinite(df[metric].to_numpy(dtype=float)).any()


def curves(df, metric: str):
    """{task: {variant: (steps [T], mean [T], std [T], seeds)}} over the evaluated rows."""
    out: Dict[str, Dict[str, tuple]] = {}
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))]
    for (task, variant), g in d.groupby(["task", "variant"], sort=False):
        piv = g.pivot_table(index="env_steps", columns="seed", values=metric, aggfunc="last")
        vals = piv.to_numpy(dtype=float)
        out.setdefault(task, {})[variant] = (piv.index.to_numpy(), np.nanmean(vals, 1),
                                             np.nanstd(vals, 1), vals.shape[1])
    return out


def final_scores(df, metric: str) -> Dict[str, Dict[str, np.ndarray]]:
    """{task: {variant: last evaluation of each seed's run}} (runs never evaluated left out)."""
    out: Dict[str, Dict[str, np.ndarray]] = {}
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))].sort_values("env_steps")
    for (task, variant), g in d.groupby(["task", "variant"], sort=False):
        out.setdefault(task, {})[variant] = g.groupby("seed")[metric].last().to_numpy(dtype=float)
    return out


def last_eval_steps(df, metric: str) -> Dict[str, int]:
    """Env steps of the latest evaluation every run of the task has reached."""
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))]
    per_run = d.groupby(["task", "variant", "seed"])["env_steps"].max()
    return {t: int(g.min()) for t, g in per_run.groupby(level=0)}


def plot_curves(cur, tasks: List[str], variants: List[str], metric: str, path: str) -> str:
    """Learning curves, one panel per task (3 per row), mean line and std band per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows + 0.6), squeeze=False)
    colors = colors_for(variants)
    for ax, task in zip(axes.flat, tasks):
        for v in variants:
            if v not in cur.get(task, {}):
                continue
            x, mean, std, n = cur[task][v]
            ax.plot(x, mean, color=colors[v], lw=1.6, label=v)
            ax.fill_between(x, mean - std, mean + std, color=colors[v], alpha=0.2, lw=0)
        ax.set_title(task)
        ax.set_xlabel("environment steps")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel(YLABEL.get(metric, metric))
    for ax in list(axes.flat)[len(tasks):]:
        ax.set_visible(False)
    handles = [plt.Line2D([], [], color=colors[v], lw=2) for v in variants]
    fig.legend(handles, variants, loc="lower center", ncol=min(len(variants), 6), frameon=False)
    fig.tight_layout(rect=(0, 0.42 / (3.2 * rows + 0.6), 1, 1))
    fig.savefig(path, dpi=120, bbox_inches="tight")  # the legend may be wider than the panels
    plt.close(fig)
    return path


def fmt_mean_std(x) -> str:
    """"mean ± std" with decimals suited to the magnitude (returns ~1000s or success rates)."""
    m, s = float(np.mean(x)), float(np.std(x))
    big = max(abs(m), s)
    d = 0 if big >= 100 else 1 if big >= 10 else 2 if big >= 1 else 3
    return f"{m:.{d}f} ± {s:.{d}f}"


def table_markdown(final, steps: Dict[str, int], tasks: List[str], variants: List[str], metric: str) -> str:
    """Markdown table: one row per task, "mean ± std (n)" of the final scores per variant."""
    lines = [f"Final {YLABEL.get(metric, metric)} (last evaluation; mean ± std over seeds, n seeds)", "",
             "| task | env steps | " + " | ".join(variants) + " |",
             "|---|---|" + "---|" * len(variants)]
    for t in tasks:
        cells = []
        for v in variants:
            s = final.get(t, {}).get(v)
            cells.append("–" if s is None or not len(s) else f"{fmt_mean_std(s)} ({len(s)})")
        lines.append(f"| {t} | {steps.get(t, '')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def iqm_markdown(agg: Dict[str, dict], variants: List[str], metric: str, norm: str, reps: int) -> str:
    """Markdown table of the IQM and its stratified-bootstrap CI per variant."""
    lines = [f"Aggregate IQM of the final {YLABEL.get(metric, metric)} ({norm}), "
             f"95% stratified-bootstrap CI ({reps} replicates)", "",
             "| method | IQM | 95% CI | runs | tasks |", "|---|---|---|---|---|"]
    for v in variants:
        if v in agg:
            a = agg[v]
            lines.append(f"| {v} | {a['iqm']:.3f} | [{a['ci_low']:.3f}, {a['ci_high']:.3f}] | "
                         f"{a['runs']} | {a['tasks']} |")
    return "\n".join(lines) + "\n"


def plot_iqm(agg: Dict[str, dict], variants: List[str], path: str, xlabel: str) -> str:
    """Horizontal interval plot of the IQM with its CI per variant (rliable's style)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    vs = [v for v in variants if v in agg]
    colors = colors_for(variants)
    fig, ax = plt.subplots(figsize=(5, 0.5 * len(vs) + 1.2))
    for i, v in enumerate(vs):
        a = agg[v]
        ax.barh(i, a["ci_high"] - a["ci_low"], left=a["ci_low"], height=0.6, color=colors[v], alpha=0.35)
        ax.plot([a["iqm"]] * 2, [i - 0.3, i + 0.3], color=colors[v], lw=2.5)
    ax.set_yticks(range(len(vs)), vs)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_title("IQM (95% stratified bootstrap CI)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # long variant labels stay inside the image
    plt.close(fig)
    return path


def _write(path: str, text: str) -> str:
    with open(path, "w") as f:
        f.write(text)
    return path


def redraw(results_dir: str, metric: Optional[str] = None, reps: int = 2000, seed: int = 0,
           more_dirs: Sequence[str] = ()) -> List[str]:
    """Write all_runs.csv, the learning curves, final-score table and IQM; returns the paths.

    Runs are read from ``results_dir`` and any ``more_dirs`` (e.g. methods run
    as separate commands); everything is written to ``results_dir``.
    ``metric`` defaults to ``eval_success`` where runs logged it (MetaWorld), else
    ``eval_return``. Success rates are aggregated unnormalised (reference 0..1);
    returns are min-max normalised per task over all its runs' final scores.
    """
    df = load_runs(results_dir, more_dirs)
    man = _manifest(results_dir)
    metric = metric or ("eval_success" if has_metric(df, "eval_success") else "eval_return")
    if not has_metric(df, metric):
        raise ValueError(f"no evaluations of {metric!r} in {results_dir} yet")
    tasks = [t for t in man.get("tasks", []) if t in set(df["task"])]
    tasks += sorted(set(df["task"]) - set(tasks))
    variants = variant_order(df["variant"].unique(), man)
    paths = [os.path.join(results_dir, "all_runs.csv")]
    df.to_csv(paths[0], index=False)
    j = lambda name: os.path.join(results_dir, name)  # noqa: E731
    paths.append(plot_curves(curves(df, metric), tasks, variants, metric, j("learning_curves.png")))
    table = ""
    for m in [metric] + [x for x in ("eval_return",) if x != metric and has_metric(df, x)]:
        table += table_markdown(final_scores(df, m), last_eval_steps(df, m), tasks, variants, m) + "\n"
        if m != metric:
            paths.append(plot_curves(curves(df, m), tasks, variants, m, j("learning_curves_return.png")))
    paths.append(_write(j("final_scores.md"), table))
    refs = None
    norm = "min-max normalised per task over all its runs"
    if metric == "eval_success":
        refs, norm = {t: (0.0, 1.0) for t in tasks}, "success rate, not rescaled"
    agg = stats.aggregate(final_scores(df, metric), refs=refs, reps=reps, seed=seed)
    paths.append(_write(j("iqm.md"), iqm_markdown(agg, variants, metric, norm, reps)))
    paths.append(_write(j("iqm.json"), json.dumps({"metric": metric, "normalisation": norm, "reps": reps,
                                                   "methods": agg}, indent=1)))
    short = "success rate" if metric == "eval_success" else f"min-max normalised {YLABEL.get(metric, metric)}"
    paths.append(plot_iqm(agg, variants, j("iqm.png"), f"IQM of final {short}"))
    return paths


def main(argv=None) -> int:
    """``python -m experiments.plot RESULTS_DIR``: re-draw everything from the saved CSVs."""
    p = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results_dir", help="read its <task>/*_seed*.csv and write the figures here")
    p.add_argument("more_dirs", nargs="*", help="further results dirs whose runs are drawn too")
    p.add_argument("--metric", default=None, help="eval_return or eval_success (default: auto)")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    args = p.parse_args(argv)
    try:
        for path in redraw(args.results_dir, args.metric, args.reps, more_dirs=args.more_dirs):
            print(f"wrote {path}")
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
