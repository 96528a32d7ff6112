"""``python -m experiments.diagnostics.stability RESULTS_DIR [--from A --to B]``: the ``stability.md`` table of
:mod:`foda_jax.analysis.stability` for a results folder, over the second half of each run or a
window of env steps (lo, hi]."""
from __future__ import annotations

import argparse
import sys

from foda_jax.analysis.plot import load_runs, variant_order
from foda_jax.analysis.stability import stability_markdown, stability_summary


def main(argv=None) -> int:
    """CLI: print the stability table of a results folder, over a window of env steps if given."""
    ap = argparse.ArgumentParser(prog="python -m experiments.diagnostics.stability",
                                 description="the stability.md table of a results folder")
    ap.add_argument("results_dir", metavar="RUN_DIR", help="a results folder or run directory")
    ap.add_argument("--from", dest="lo", type=float, default=None, help="window start, env steps (exclusive)")
    ap.add_argument("--to", dest="hi", type=float, default=None, help="window end, env steps (inclusive)")
    ap.add_argument("--metric", default="eval_return")
    ap.add_argument("--frac", type=float, default=0.5, help="a drop: below frac x the run's best so far")
    args = ap.parse_args(argv)
    if (args.lo is None) != (args.hi is None) or (args.lo is not None and args.hi <= args.lo):
        print("error: give both --from and --to, with --to above --from", file=sys.stderr)
        return 2
    window = None if args.lo is None else (args.lo, args.hi)
    try:
        df = load_runs(args.results_dir)
        if args.metric not in df:
            raise ValueError(f"no column {args.metric!r} in {args.results_dir}")
        rows = stability_summary(df, args.metric, args.frac, window)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(stability_markdown(rows, variant_order(df["variant"].unique()), args.metric, args.frac, window))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
