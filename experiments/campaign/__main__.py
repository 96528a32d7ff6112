"""``python -m experiments.campaign {status,run,command,merge,rate,page}``: the paper's experiment, entry by entry."""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional

import os

from experiments.campaign import manifest, store
from foda_jax import flag_types


def parser() -> argparse.ArgumentParser:
    """The campaign's commands."""
    p = argparse.ArgumentParser(prog="python -m experiments.campaign", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("status", help="every entry: complete, partial (step reached) or not started")
    s.add_argument("--results", default="docs/results/campaign", help="where merged entries live")
    r = sub.add_parser("run", help="run one entry's programs (on a GPU machine)")
    r.add_argument("entry")
    r.add_argument("--out", required=True, help="work directory (the entry goes to OUT/ENTRY/)")
    r.add_argument("--max-minutes", type=float, default=None,
                   help="stop every program cleanly by then (saved; merge keeps what ran)")
    r.add_argument("--program", type=int, action="append", default=None,
                   help="run only this program of a split entry (repeatable)")
    r.add_argument("--detach", action="store_true", help="start in a new process session and return")
    c = sub.add_parser("command", help="print the commands that reproduce an entry")
    c.add_argument("entry")
    m = sub.add_parser("merge", help="put a run's output (OUT/ENTRY, finished or not) into the results")
    m.add_argument("src", help="a campaign run's folder OUT/ENTRY")
    m.add_argument("--entry", default=None, help="the entry (default: the folder's name)")
    m.add_argument("--results", default=store.RESULTS)
    t = sub.add_parser("rate", help="record a rate job: a program's timing.csv, for the cost projections")
    t.add_argument("timing", help="the program's <task>/timing.csv")
    t.add_argument("--entry", required=True)
    t.add_argument("--program", type=int, default=0)
    t.add_argument("--device", required=True, help="the card it ran on, e.g. 'NVIDIA H100 80GB HBM3'")
    t.add_argument("--command", required=True, help="the command that ran")
    t.add_argument("--results", default=store.RESULTS)
    g = sub.add_parser("page", help="redraw the campaign section of docs/results.md and README's results table")
    g.add_argument("--results", default=store.RESULTS)
    g.add_argument("--doc", default=os.path.join("docs", "results.md"))
    g.add_argument("--readme", default="README.md", help="the README, whose results table is redrawn too")
    g.add_argument("--bootstrap-reps", dest="reps", type=int, default=2000, help="bootstrap replicates")
    flag_types.add_alias(g, "--reps", "reps", int)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point; one-line errors, exit 2."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    try:
        if args.cmd == "run":
            manifest.entry(args.entry)
            from experiments.campaign import run

            if args.detach:
                return run.detach(argv, args.out, args.entry)
            return run.run_entry(args.entry, args.out, args.max_minutes, args.program)
        if args.cmd == "command":
            e = manifest.entry(args.entry)
            for variants in e.program_variants():
                print(manifest.program_command(variants, manifest.program_argv(e, variants, "RUN_DIR", None)))
            return 0
        if args.cmd == "merge":
            name = args.entry or os.path.basename(os.path.normpath(args.src))
            written = store.merge(args.src, name, args.results)
            print(f"{name}: {len(written)} files into {store.entry_dir(args.results, name)}")
            return 0
        from experiments.campaign import page, status

        if args.cmd == "rate":
            manifest.entry(args.entry)
            rec = status.record_rate(args.results, args.entry, args.program, args.timing, args.device, args.command)
            print(f"{args.entry} program {args.program}: {rec['env_steps_per_s']:,.0f} env-steps/s on {args.device}")
            return 0
        if args.cmd == "page":
            page.write(args.doc, page.render(args.results, args.reps))
            page.write(args.readme, page.readme_table(args.results, args.reps))
            print(f"wrote the campaign section of {args.doc} and the results table of {args.readme}")
            return 0
        print(status.render(status.table(args.results)))
        return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
