"""FoDA's eta0 sensitivity (the paper's Figure 7): eta0 values vmapped in one program per task.

``foda-sensitivity --tasks=cheetah-run,walker-run --eta0=5,10,15 --num-seeds=3``

Only ``foda`` runs; every eta0 x seed of a task shares one compiled program
(eta0 is the traced ``Hyper.inv_eta0``). Outputs are those of
``foda-compare`` under ``--run-dir`` (default ``results/sensitivity``),
with per-run CSVs ``<task>/foda_eta0-<e>_seed<k>.csv`` and one curve per eta0.
"""
from __future__ import annotations

import argparse
from typing import List, Optional

from foda_jax import compare, flag_types, flags


def parser() -> argparse.ArgumentParser:
    """Argument parser of ``foda-sensitivity``."""
    p = argparse.ArgumentParser(prog=flag_types.prog_name("python -m foda_jax.sensitivity"), description=__doc__,
                                formatter_class=flags.HelpFormatter)
    p.add_argument("--suite", choices=sorted(compare.SUITES), default="dmc",
                   help="suite whose step count is the default")
    compare.add_compare_flags(p)
    p.set_defaults(tasks=["cheetah-run", "walker-run"], num_seeds=3, eta0=[5.0, 10.0, 15.0])
    return p


def main(argv: Optional[List[str]] = None) -> int:
    """Entry point: the compare pipeline with methods = foda and an eta0 sweep."""
    p = parser()
    p.set_defaults(method=["foda"], measure_cost=False)
    return compare.main(argv, sweep_eta0=True, prog_parser=p)


if __name__ == "__main__":
    raise SystemExit(main())
