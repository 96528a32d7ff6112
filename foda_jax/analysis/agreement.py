"""Do two results folders agree within seed noise? Method by method, at one step.

``foda-agreement DIR_A DIR_B [--at STEPS] [--metric eval_return]``

A change that should not alter learning (more envs per run at the same
updates per env step, bf16 matmuls, another card) is run as its own results
folder and compared with the reference folder here. For every (task,
variant) that both folders ran, each run contributes its evaluation at the
latest step at or before ``--at`` (default: the latest step that every run
of both folders reached; an ``--at`` past it is refused, as a run that
stopped before it would be scored at an earlier step), and the table reports both groups' means and
standard deviations, the difference B - A, Welch's t-test (unequal
variances) and the probability that a run of B scores above a run of A,
with its 95% bootstrap interval (:func:`foda_jax.analysis.stats.poi_ci`).
With 5 seeds per group only large effects are visible; the table says so
by its p-values and intervals, not by a verdict.
"""
from __future__ import annotations

import argparse
import sys
from typing import Dict, List, Optional, Sequence

import numpy as np

from foda_jax import flag_types
from foda_jax.analysis import stats
from foda_jax.analysis.plot import final_scores, last_eval_steps, load_runs, variant_order


def common_step(frames: Sequence, metric: str) -> int:
    """The latest evaluation step that every run of every frame has reached."""
    ends = [last_eval_steps(df, metric) for df in frames]
    if not all(ends):
        raise ValueError(f"no finite {metric!r} in a results folder")
    return min(min(e.values()) for e in ends)


def scores_at(df, metric: str, at: int) -> Dict[tuple, np.ndarray]:
    """{(task, variant): [n] each seed's ``metric`` at its latest evaluation step <= ``at``}."""
    final = final_scores(df[df["env_steps"] <= at], metric)
    return {(task, variant): x for task, by in final.items() for variant, x in by.items()}


def welch(a: np.ndarray, b: np.ndarray) -> tuple:
    """Welch's t statistic and two-sided p-value for mean(b) - mean(a); NaN with fewer than 2 runs
    in a group or no spread in either."""
    from scipy import stats as sps

    if len(a) < 2 or len(b) < 2 or np.var(a) + np.var(b) == 0.0:
        return float("nan"), float("nan")
    t, p = sps.ttest_ind(b, a, equal_var=False)
    return float(t), float(p)


def compare(df_a, df_b, metric: str = "eval_return", at: Optional[int] = None, reps: int = 2000,
            seed: int = 0) -> List[dict]:
    """One row per (task, variant) both frames ran: counts, means, population stds, B - A,
    Welch's t and p, and P(B > A) with its 95% bootstrap interval. ``at`` (default: the latest
    step every run was evaluated at) may not pass that step (ValueError)."""
    common = common_step([df_a, df_b], metric)
    at = common if at is None else int(at)
    if at > common:
        raise ValueError(f"--at {at:,} is past the last evaluation of some run ({common:,}): "
                         f"that run would be scored at an earlier step")
    sa, sb = scores_at(df_a, metric, at), scores_at(df_b, metric, at)
    order = variant_order([v for _, v in sa])
    rows = []
    for key in sorted(set(sa) & set(sb), key=lambda k: (k[0], order.index(k[1]))):
        a, b = sa[key], sb[key]
        t, p = welch(a, b)
        poi, lo, hi = stats.poi_ci([b], [a], reps=reps, seed=seed)
        rows.append({"task": key[0], "variant": key[1], "at": at, "n_a": len(a), "n_b": len(b),
                     "mean_a": float(a.mean()), "std_a": float(a.std()), "mean_b": float(b.mean()),
                     "std_b": float(b.std()), "diff": float(b.mean() - a.mean()), "t": t, "p": p,
                     "poi": poi, "poi_low": lo, "poi_high": hi})
    if not rows:
        raise ValueError("the two folders share no (task, variant) with evaluations")
    return rows


def table(rows: List[dict], name_a: str, name_b: str) -> str:
    """The rows as a markdown table (A and B named in the header)."""
    head = (f"| task | variant | at step | A: {name_a} mean ± std (n) | B: {name_b} mean ± std (n) | B - A "
            f"| Welch t, p | P(B > A) [95% CI] |\n|---|---|---|---|---|---|---|---|\n")
    body = "".join(
        f"| {r['task']} | {r['variant']} | {r['at']:,} | {r['mean_a']:.1f} ± {r['std_a']:.1f} ({r['n_a']}) "
        f"| {r['mean_b']:.1f} ± {r['std_b']:.1f} ({r['n_b']}) | {r['diff']:+.1f} | {r['t']:.2f}, {r['p']:.2f} "
        f"| {r['poi']:.2f} [{r['poi_low']:.2f}, {r['poi_high']:.2f}] |\n" for r in rows)
    return head + body


def main(argv=None) -> int:
    """CLI: print the agreement table of two results folders; exit 2 on bad input."""
    ap = argparse.ArgumentParser(prog=flag_types.prog_name("python -m foda_jax.analysis.agreement"), description=__doc__.split("\n")[0])
    ap.add_argument("dir_a", metavar="RUN_DIR_A", help="the reference results folder or run directory (A)")
    ap.add_argument("dir_b", metavar="RUN_DIR_B", help="the results folder or run directory compared with it (B)")
    ap.add_argument("--at", type=int, default=None, help="env step (default: the latest every run reached)")
    ap.add_argument("--metric", default="eval_return")
    ap.add_argument("--bootstrap-reps", dest="reps", type=int, default=2000, help="bootstrap resamples")
    flag_types.add_alias(ap, "--reps", "reps", int)
    args = ap.parse_args(argv)
    try:
        df_a, df_b = load_runs(args.dir_a), load_runs(args.dir_b)
        for name, df in (("A", df_a), ("B", df_b)):
            if args.metric not in df:
                raise ValueError(f"folder {name} has no column {args.metric!r}")
        rows = compare(df_a, df_b, args.metric, args.at, args.reps)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(rows, args.dir_a, args.dir_b), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
