"""Does a resumed run match an uninterrupted one on this device?

``python -m experiments.diagnostics.resume_check --out DIR [--tol 1e-4] -- TRAIN_FLAGS...``

Runs the training CLI three times with the same ``TRAIN_FLAGS`` (which must
include ``--steps N``): straight to N steps in ``DIR/straight``; to N/2 steps
in ``DIR/resumed``, then ``--resume`` to N. It then compares the two final
checkpoints leaf by leaf and the two ``metrics.csv`` files column by column
and prints, per leaf group and for the logged metrics, the largest absolute
difference and the largest difference relative to the leaf's scale. On the
CPU the two are bit-identical (tests/test_checkpoint.py); on a GPU,
reductions may be ordered differently between two compilations of the same
program, so the check asks that the logged metrics of the first chunk after the resume
point agree to ``--tol`` (relative, default 1e-4), and reports how far the
runs drifted by the end (RL training is chaotic: tiny differences grow).

Writes ``DIR/resume_check.json``. Exit 0: identical, or within tolerance at
the first comparison point; 1: not; 2: bad input.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional

import numpy as np

from foda_jax.flags import HelpFormatter


def _steps(flags: List[str]) -> int:
    """The value of ``--steps`` in ``flags`` (either ``--steps N`` or ``--steps=N``)."""
    for i, f in enumerate(flags):
        if f == "--steps" and i + 1 < len(flags):
            return int(flags[i + 1])
        if f.startswith("--steps="):
            return int(f.split("=", 1)[1])
    raise SystemExit("error: TRAIN_FLAGS must include --steps N")


def _with_steps(flags: List[str], n: int) -> List[str]:
    """``flags`` with its ``--steps`` value replaced by ``n``."""
    out, skip = [], False
    for f in flags:
        if skip:
            skip = False
            continue
        if f == "--steps":
            skip = True
            continue
        if not f.startswith("--steps="):
            out.append(f)
    return out + ["--steps", str(n)]


def leaf_diffs(a, b) -> Dict[str, Dict[str, float]]:
    """Per top-level field of two TrainStates: max |a-b| and max |a-b| / max(|a|, tiny)."""
    import jax

    out: Dict[str, Dict[str, float]] = {}
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    for (path, x), (_, y) in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype.kind not in "fiub" or x.size == 0:
            continue
        group = jax.tree_util.keystr(path[:1] if jax.tree_util.keystr(path[:1]) == ".hyper" else path[:2])
        d = np.abs(x.astype(np.float64) - y.astype(np.float64))
        d = np.where(np.isnan(d) & np.isnan(x) & np.isnan(y), 0.0, d)
        scale = max(float(np.nanmax(np.abs(x))), 1e-12)
        g = out.setdefault(group, {"max_abs": 0.0, "max_rel": 0.0, "identical": True})
        g["max_abs"] = max(g["max_abs"], float(np.nanmax(d)))
        g["max_rel"] = max(g["max_rel"], float(np.nanmax(d)) / scale)
        g["identical"] = g["identical"] and bool(np.array_equal(x, y, equal_nan=True))
    return out


def metric_diffs(path_a: str, path_b: str, first_step: int) -> Dict[str, Dict[str, float]]:
    """Per metrics.csv column: max relative difference at the first logged step >= first_step, and overall."""
    import pandas as pd

    a, b = pd.read_csv(path_a), pd.read_csv(path_b)
    b = b.drop_duplicates(subset=["run", "env_steps"], keep="last")
    m = a.merge(b, on=["run", "env_steps"], suffixes=("_a", "_b"))
    first = m[m.env_steps >= first_step].env_steps.min()
    out = {}
    for c in a.columns:
        if c in ("run", "env_steps") or a[c].dtype.kind not in "fi":
            continue
        x, y = m[c + "_a"].to_numpy(float), m[c + "_b"].to_numpy(float)
        rel = np.abs(x - y) / np.maximum(np.abs(x), 1e-6)
        rel = np.where(np.isnan(x) & np.isnan(y), 0.0, rel)
        at_first = rel[m.env_steps.to_numpy() == first]
        out[c] = {"rel_first": float(np.nanmax(at_first)) if at_first.size else float("nan"),
                  "rel_max": float(np.nanmax(rel)) if rel.size else float("nan")}
    return {"first_step": int(first), "columns": out}


def main(argv: Optional[List[str]] = None) -> int:
    """Run straight / half + resume, compare, print; exit 0 within tolerance."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv and not {"-h", "--help"} & set(argv):
        print("error: usage: python -m experiments.diagnostics.resume_check --out DIR [--tol T] -- TRAIN_FLAGS",
              file=sys.stderr)
        return 2
    cut = argv.index("--") if "--" in argv else len(argv)
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.resume_check",
                                usage="%(prog)s --out DIR [--tol T] -- TRAIN_FLAGS...",
                                description=__doc__.split("\n")[0], formatter_class=HelpFormatter)
    p.add_argument("--out", required=True, help="directory of the two runs and resume_check.json")
    p.add_argument("--tol", type=float, default=1e-4, help="largest relative difference counted as equal")
    args = p.parse_args(argv[:cut])
    flags = argv[cut + 1:]
    n = _steps(flags)
    from foda_jax import cli
    from foda_jax.runner.rundir import checkpoint

    straight, resumed = os.path.join(args.out, "straight"), os.path.join(args.out, "resumed")
    for d, steps in ((straight, n), (resumed, n // 2)):
        rc = cli.main(_with_steps(flags, steps) + ["--run-dir", d, "--no-progress"])
        if rc != 0:
            print(f"error: training into {d} exited {rc}", file=sys.stderr)
            return 2
    rc = cli.main(["--resume", resumed, "--steps", str(n), "--no-progress"])
    if rc != 0:
        print(f"error: resuming {resumed} exited {rc}", file=sys.stderr)
        return 2
    state = leaf_diffs(checkpoint.load(straight).state, checkpoint.load(resumed).state)
    metrics = metric_diffs(os.path.join(straight, "metrics.csv"), os.path.join(resumed, "metrics.csv"), n // 2 + 1)
    identical = all(g["identical"] for g in state.values())
    first_ok = all(v["rel_first"] <= args.tol or np.isnan(v["rel_first"]) for v in metrics["columns"].values())
    report = {"flags": flags, "steps": n, "tol": args.tol, "identical_final_state": identical,
              "metrics_within_tol_at_first_step_after_resume": first_ok, "state": state, "metrics": metrics}
    import jax

    report["device"] = str(jax.devices()[0].device_kind)
    with open(os.path.join(args.out, "resume_check.json"), "w") as f:
        json.dump(report, f, indent=1)
    print(f"device {report['device']}: final state bit-identical: {identical}")
    for g, v in state.items():
        print(f"  state {g:<28} max|diff| {v['max_abs']:.3g}  rel {v['max_rel']:.3g}")
    print(f"metrics at env step {metrics['first_step']} (first logged after the resume) and overall, max rel diff:")
    for c, v in metrics["columns"].items():
        print(f"  {c:<28} {v['rel_first']:.3g}  {v['rel_max']:.3g}")
    ok = identical or first_ok
    print("PASS" if ok else "FAIL", f"(tol {args.tol:g})")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
