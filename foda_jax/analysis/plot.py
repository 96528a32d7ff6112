"""Re-draw every figure and table of a results directory from its CSVs.

``foda-plot RESULTS_DIR [MORE_DIRS ...] [--metric eval_return] [--refs FILE] [--band std|ci]``

Reads the per-run CSVs ``RESULTS_DIR/<task>/<variant>_seed<k>.csv`` written
by ``foda-compare`` / ``foda-sensitivity``, or the runs of a
``foda-train`` run directory (its ``metrics.csv``) or of a multi-host run's
directory (its ``hostI-of-H/`` folders, read as one run;
:mod:`foda_jax.analysis.rundirs`), and writes into ``RESULTS_DIR``:

* ``all_runs.csv``: every row of every run (long format, ``task`` column);
* ``learning_curves.png``: one panel per task, the mean over seeds of the
  evaluation metric with a band of +-1 standard deviation over seeds
  (``--band std``, the default) or the 95% bootstrap CI of that mean over
  seeds (``--band ci``), one colour per method, seed counts in the legend
  (MetaWorld: success rate; ``learning_curves_return.png`` has the returns);
* ``final_scores.md``: mean +- std over seeds of each run's last evaluation;
* ``iqm.md``, ``iqm.json``, ``iqm.png``: the interquartile mean and the mean
  across tasks and seeds of normalised final scores, with stratified-bootstrap
  95% confidence intervals;
* ``profiles.png``, ``profiles.json``: performance profiles (fraction of runs
  whose normalised final score exceeds tau) with 95% stratified-bootstrap bands;
* ``poi.md``, ``poi.json``, ``poi.png``: the probability of improvement
  P(X > Y) for each pair of methods, with 95% stratified-bootstrap CIs;
* ``auc.md``, ``auc.json``: each run's area under its evaluation curve, as the
  step-weighted mean of the metric (trapezoid rule over env steps, divided by
  the span) up to the latest evaluation every run of the task reached, its mean
  +- std over seeds, and the probability of improvement on these areas;
* ``weights.md``: what each method's critic weight did, from the logged
  learning chunks (FoDA's factor: its quantiles and correlation with the
  episode step; every method's effective sample size, largest weight and
  critic loss), per run over the whole run and its last quarter, then the
  median and range over seeds (``foda_jax.analysis.weights``).

Final scores are normalised by fixed per-task (random, reference) scores
(``foda_jax.analysis.references``: DM Control return / 1000, MetaWorld success
rate as it is, a table for the builtin and Brax tasks); ``--refs FILE`` adds or
replaces pairs. Every method, and every grid point of a method such as
``foda eta0=5``, is aggregated on its own runs. Standard deviations are
population ones (numpy's default, ddof = 0).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional, Sequence

import numpy as np

from foda_jax import flag_types
from foda_jax.analysis import aggregate, figures, rundirs, stability, tables, weights
from foda_jax.analysis.references import load_refs
from foda_jax.analysis.stats import seed_mean_band

BANDS = {"std": "mean ± 1 std over seeds", "ci": "mean, 95% bootstrap CI over seeds"}


def load_runs(results_dir: str, more_dirs: Sequence[str] = ()):
    """Every run of ``results_dir`` (and ``more_dirs``) as one DataFrame (task column included).

    Each directory is a suite's results folder or task folder, a train run
    directory or a multi-host run's (:func:`foda_jax.analysis.rundirs.dir_rows`);
    with ``more_dirs``, ``results_dir`` may hold none (the figures' folder).
    A variant whose runs carry several eta0 (or lfiw_temp) values, e.g. after
    merging results dirs, is split into one variant per value.
    FileNotFoundError (one line) if no directory holds a run.
    """
    import pandas as pd

    frames = []
    for i, d in enumerate((results_dir, *more_dirs)):
        try:
            frames.append(rundirs.dir_rows(d))
        except FileNotFoundError:
            if i > 0 or not more_dirs:
                raise
    if not frames:
        raise FileNotFoundError(f"no runs under {', '.join(more_dirs)} (nor {results_dir})")
    df = pd.concat(frames, ignore_index=True)
    df = split_grid_points(df)
    return df.drop_duplicates(subset=["task", "variant", "seed", "env_steps"], keep="first")


def split_grid_points(df):
    """Rename a variant whose rows hold several values of eta0 or lfiw_temp to ``variant eta0=<v>``."""
    df = df.copy()
    for col in ("eta0", "lfiw_temp"):
        if col not in df:
            continue
        for v, g in df.groupby("variant"):
            if g[col].nunique() > 1:
                rows = df["variant"] == v
                df.loc[rows, "variant"] = [f"{v} {col}={x:g}" for x in df.loc[rows, col]]
    return df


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
    order = figures.ORDER

    def key(v):
        return rank.get(v, len(known)), order.index(v) if v in order else len(order), v
    return sorted(set(variants), key=key)


def has_metric(df, metric: str) -> bool:
    """True if ``metric`` is a column with at least one finite value."""
    return metric in df and np.isfinite(df[metric].to_numpy(dtype=float)).any()


def curves(df, metric: str, band: str = "std", reps: int = 2000, seed: int = 0):
    """{task: {variant: (steps [T], mean [T], low [T], high [T], seeds)}} over the evaluated rows.

    ``band``: ``"std"`` gives mean -+ the population std over seeds, ``"ci"``
    the 95% bootstrap percentile interval of the mean over seeds.
    """
    if band not in BANDS:
        raise ValueError(f"band must be one of {sorted(BANDS)}, got {band!r}")
    out: Dict[str, Dict[str, tuple]] = {}
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))]
    for (task, variant), g in d.groupby(["task", "variant"], sort=False):
        piv = g.pivot_table(index="env_steps", columns="seed", values=metric, aggfunc="last")
        vals = piv.to_numpy(dtype=float)
        mean = np.nanmean(vals, 1)
        if band == "std":
            lo, hi = mean - np.nanstd(vals, 1), mean + np.nanstd(vals, 1)
        else:
            lo, hi = seed_mean_band(vals, reps, 0.95, seed)
        out.setdefault(task, {})[variant] = (piv.index.to_numpy(), mean, lo, hi, vals.shape[1])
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


def run_auc(steps, values) -> float:
    """Area under one run's evaluation curve over its span, divided by the span: the
    trapezoid-rule mean of ``values`` [E] over ``steps`` [E] (increasing). One point: its value."""
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    if steps.ndim != 1 or steps.shape != values.shape or not len(steps):
        raise ValueError(f"steps and values must be equal-length 1-D arrays, got {steps.shape}, {values.shape}")
    if len(steps) == 1:
        return float(values[0])
    if np.any(np.diff(steps) <= 0):
        raise ValueError("steps must increase")
    return float(np.sum(np.diff(steps) * (values[1:] + values[:-1]) / 2) / (steps[-1] - steps[0]))


def auc_scores(df, metric: str) -> Dict[str, Dict[str, np.ndarray]]:
    """{task: {variant: per-seed :func:`run_auc`}}, each run cut at the latest evaluation
    every run of its task reached (:func:`last_eval_steps`), so all runs cover one span."""
    upto = last_eval_steps(df, metric)
    d = df[np.isfinite(df[metric].to_numpy(dtype=float))].sort_values("env_steps")
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for (task, variant), g in d[d["env_steps"] <= d["task"].map(upto)].groupby(["task", "variant"], sort=False):
        out.setdefault(task, {})[variant] = np.array(
            [run_auc(r["env_steps"], r[metric]) for _, r in g.groupby("seed")])
    return out


def write_auc(df, tasks, variants, metric, refs, reps, seed, j) -> List[str]:
    """``auc.md`` and ``auc.json``: the per-run curve areas of :func:`auc_scores` and their
    probabilities of improvement (normalised by the same references as the final scores)."""
    auc = {t: a for t, a in auc_scores(df, metric).items() if t in tasks}
    normed, _ = aggregate.normalise_final(auc, metric, refs)
    pairs = aggregate.improvement_pairs(normed, variants, reps, seed=seed)
    text = tables.final_markdown(auc, last_eval_steps(df, metric), tasks, variants, metric, what="auc")
    text += "\n" + tables.poi_markdown(pairs, variants, metric, reps, what="area under the curve of the")
    runs = {t: {v: x.tolist() for v, x in a.items()} for t, a in auc.items()}
    return [_write(j("auc.md"), text),
            _write(j("auc.json"), json.dumps({"metric": metric, "upto_steps": last_eval_steps(df, metric),
                                              "runs": runs, "reps": reps, "confidence": 0.95, "pairs": pairs},
                                             indent=1))]


def _write(path: str, text: str) -> str:
    with open(path, "w") as f:
        f.write(text)
    return path


def redraw(results_dir: str, metric: Optional[str] = None, reps: int = 2000, seed: int = 0,
           more_dirs: Sequence[str] = (), refs_path: Optional[str] = None, band: str = "std") -> List[str]:
    """Write all_runs.csv, the learning curves, final-score table and the aggregates; returns the paths.

    Runs are read from ``results_dir`` and any ``more_dirs`` (e.g. methods run
    as separate commands); everything is written to ``results_dir``.
    ``metric`` defaults to ``eval_success`` where runs logged it (MetaWorld), else
    ``eval_return``. The curves and final-score table are written first; a task
    without reference scores then raises ValueError naming it and ``--refs``.
    """
    refs = load_refs(refs_path) if refs_path else None
    df = load_runs(results_dir, more_dirs)
    man = _manifest(results_dir)
    metric = metric or ("eval_success" if has_metric(df, "eval_success") else "eval_return")
    if not has_metric(df, metric):
        raise ValueError(f"no evaluations of {metric!r} in {results_dir} yet")
    tasks = [t for t in man.get("tasks", []) if t in set(df["task"])]
    tasks += sorted(set(df["task"]) - set(tasks))
    variants = variant_order(df["variant"].unique(), man)
    j = lambda name: os.path.join(results_dir, name)  # noqa: E731
    paths = [j("all_runs.csv")]
    df.to_csv(paths[0], index=False)
    table = ""
    drawn = [(metric, "learning_curves.png")]
    if metric != "eval_return" and has_metric(df, "eval_return"):
        drawn.append(("eval_return", "learning_curves_return.png"))
    for m, name in drawn:
        cur = curves(df, m, band, reps, seed)
        paths.append(figures.plot_curves(cur, tasks, variants, m, BANDS[band], j(name)))
        table += tables.final_markdown(final_scores(df, m), last_eval_steps(df, m), tasks, variants, m) + "\n"
    paths.append(_write(j("final_scores.md"), table))
    rows = weights.weight_summary(df)
    if rows:
        paths.append(_write(j("weights.md"), weights.weights_markdown(rows, variants)))
    paths.append(_write(j("stability.md"), stability.stability_markdown(stability.stability_summary(df, metric),
                                                                        variants, metric)))
    paths += write_aggregates(final_scores(df, metric), tasks, variants, metric, refs, reps, seed, j)
    return paths + write_auc(df, tasks, variants, metric, refs, reps, seed, j)


def write_aggregates(final, tasks, variants, metric, refs, reps, seed, j) -> List[str]:
    """Normalise the final scores and write the IQM/mean, profile and probability-of-improvement outputs.

    ``j(name)`` gives the output path of a file name. Warns on stderr, one
    line per variant, where a variant has fewer than 5 seeds on a task.
    """
    final = {t: final[t] for t in tasks if t in final}
    normed, used = aggregate.normalise_final(final, metric, refs)
    for line in aggregate.few_seed_warnings(final, variants):
        print(line, file=sys.stderr)
    agg = aggregate.aggregate(normed, variants, reps, seed=seed)
    refs_json = {t: r._asdict() for t, r in used.items()}
    paths = [_write(j("iqm.md"), tables.aggregate_markdown(agg, variants, metric, reps, used)),
             _write(j("iqm.json"), json.dumps({"metric": metric, "normalisation": refs_json, "reps": reps,
                                               "confidence": 0.95, "methods": agg}, indent=1)),
             figures.plot_aggregates(agg, variants, j("iqm.png"))]
    taus = aggregate.tau_grid(normed)
    prof = aggregate.profiles(normed, variants, taus, reps, seed=seed)
    paths += [figures.plot_profiles(taus, prof, variants, j("profiles.png")),
              _write(j("profiles.json"), json.dumps({"metric": metric, "taus": taus.tolist(), "reps": reps,
                                                     "confidence": 0.95, "methods": prof}))]
    pairs = aggregate.improvement_pairs(normed, variants, reps, seed=seed)
    paths += [_write(j("poi.md"), tables.poi_markdown(pairs, variants, metric, reps)),
              _write(j("poi.json"), json.dumps({"metric": metric, "reps": reps, "confidence": 0.95,
                                                "pairs": pairs}, indent=1))]
    if pairs:
        paths.append(figures.plot_poi(pairs, variants, j("poi.png")))
    return paths


def main(argv=None) -> int:
    """``foda-plot RESULTS_DIR``: re-draw everything from the saved CSVs."""
    p = argparse.ArgumentParser(prog=flag_types.prog_name("python -m foda_jax.analysis.plot"), description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results_dir", metavar="RUN_DIR", help="a results folder (its <task>/*_seed*.csv), a train run directory or a "
                                       "multi-host run's; the figures are written here")
    p.add_argument("more_dirs", metavar="MORE_DIR", nargs="*", help="further results dirs whose runs are drawn too")
    p.add_argument("--metric", default=None, choices=("eval_return", "eval_success"),
                   help="the evaluation metric to aggregate (default: eval_success where logged)")
    p.add_argument("--bootstrap-reps", dest="reps", type=int, default=2000, help="bootstrap replicates")
    flag_types.add_alias(p, "--reps", "reps", int)
    p.add_argument("--refs", default=None, metavar="FILE",
                   help="JSON {task: [random, reference]} or CSV task,random,reference: normalisation "
                        "pairs that add to or replace the built-in table")
    p.add_argument("--band", choices=sorted(BANDS), default="std",
                   help="learning-curve band: std over seeds (default) or 95%% bootstrap CI of the mean")
    args = p.parse_args(argv)
    if args.reps < 1:
        print(f"error: --bootstrap-reps must be at least 1, got {args.reps}", file=sys.stderr)
        return 2
    try:
        for path in redraw(args.results_dir, args.metric, args.reps, more_dirs=args.more_dirs,
                           refs_path=args.refs, band=args.band):
            print(f"wrote {path}")
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
