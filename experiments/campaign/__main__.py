"""``python -m experiments.campaign {status,run,merge,page}``: the paper's experiment, entry by entry."""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from experiments.campaign import manifest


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
                print(" ".join(["python -m " + manifest.program_module(variants),
                                *manifest.program_argv(e, variants, "RUN_DIR", None)]))
            return 0
        from experiments.campaign import status

        print(status.render(status.table(args.results)))
        return 0
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
