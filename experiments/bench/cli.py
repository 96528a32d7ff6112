"""The command line of ``python -m experiments.bench``: flags, sizes, the run and its summary."""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

import jax

from experiments.bench.learner import LEARNER_VARIANTS, SEED_VARIANTS
from experiments.bench.report import Budget, Report
from experiments.bench.sections import Ctx, compare_peer, run_rows, section_items
from experiments.bench.sim import SpecCache
from experiments.bench.sizes import (BENCH_METHODS, BUDGETS, FIRST_ROW_ESTIMATE, FULL, QUICK, QUICK_BUDGETS, SECTIONS,
                                     TINY, Sizes)
from foda_jax.config import METHODS
from foda_jax.flags import HelpFormatter, task_name
from foda_jax.runner import compile_cache

DESCRIPTION = "Throughput benchmark of the learner, the simulators and training end to end."

def parser() -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.bench``."""
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=DESCRIPTION,
                                formatter_class=HelpFormatter)
    p.add_argument("--quick", action="store_true", help="CPU mode: tiny sizes, pendulum, no peer")
    p.add_argument("--tiny", action="store_true", help="with --quick: one hidden layer (the test's sizes)")
    p.add_argument("--out", default=os.path.join("results", "bench"), help="writes OUT/bench.json and bench.md")
    p.add_argument("--sections", nargs="+", default=list(SECTIONS),
                   help=f"any of {', '.join(SECTIONS)} (space or comma separated), run in this order")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per row (median reported)")
    p.add_argument("--budget", action="append", default=[], metavar="SECTION=SECONDS",
                   help="override a section's time budget")
    p.add_argument("--max-seconds", type=float, default=None, metavar="SECONDS",
                   help="limit on the whole run (default: 510 in full mode, so that it ends within a "
                        "10-minute job; --quick: none)")
    p.add_argument("--methods", default=",".join(BENCH_METHODS), help="methods of the updates section")
    p.add_argument("--e2e-method", default="sac", help="method of the e2e rows")
    p.add_argument("--e2e-variant", default="", choices=list(LEARNER_VARIANTS),
                   help="learner variant of every e2e row (e.g. 'bf16 flat-adam')")
    p.add_argument("--seed-variants", type=_variants, default=SEED_VARIANTS,
                   help=f"learner variants of the seeds section's extra rows at its largest count, comma "
                        f"separated, '' for none (any of {', '.join(v for v in LEARNER_VARIANTS if v)})")
    p.add_argument("--seed-counts", type=_ints, default=None, help="seed counts of the seeds section, e.g. 1,8")
    p.add_argument("--env-counts", type=_ints, default=None, help="env counts of the sim and e2e rows, e.g. 16,1024")
    p.add_argument("--envs", default=None,
                   help="envs of the sim and e2e rows, comma separated (default: humanoid,cheetah-run)")
    p.add_argument("--only", default=None, metavar="NAME[,NAME]",
                   help="run only the rows of these exact names, e.g. 'humanoid n=16 ups=1,cheetah-run n=1024 uniform'")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent XLA compilation cache (speeds up a rerun; '1st call s' then shrinks)")
    return p


def _variants(text: str) -> Tuple[str, ...]:
    """'bf16,last' -> ('bf16', 'last'); each a key of LEARNER_VARIANTS."""
    vals = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in vals if v not in LEARNER_VARIANTS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown variant(s) {', '.join(bad)}; valid: "
                                         f"{', '.join(v for v in LEARNER_VARIANTS if v)}")
    return vals


def _ints(text: str) -> Tuple[int, ...]:
    """'1,8,32' -> (1, 8, 32); every entry positive."""
    try:
        vals = tuple(int(v) for v in text.split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or min(vals) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return vals


def sizes_for(args: argparse.Namespace) -> Sizes:
    """QUICK (TINY with --tiny) or FULL, with the --seed-counts / --env-counts / --envs overrides applied."""
    sz = (TINY if args.tiny else QUICK) if args.quick else FULL
    if args.seed_counts:
        sz = dataclasses.replace(sz, seed_counts=args.seed_counts)
    if args.env_counts:
        sz = dataclasses.replace(sz, env_counts=args.env_counts, e2e_counts=args.env_counts)
    if args.envs:
        envs = tuple(task_name(e) for e in args.envs.split(",") if e)  # either spelling; ours from here on
        bad = [e for e in envs if e not in sz.envs]
        if bad or not envs:
            raise ValueError(f"unknown --envs {','.join(bad) or args.envs!r}; valid: {', '.join(sz.envs)}")
        sz = dataclasses.replace(sz, envs=envs)
    if any(sz.buffer % n for n in sz.e2e_counts):
        raise ValueError(f"env counts must divide the buffer size {sz.buffer}, got {sz.e2e_counts}")
    return sz


def parse_sections(values: Sequence[str]) -> List[str]:
    """Split space/comma lists into section names; ValueError on an unknown one."""
    out = [s for v in values for s in v.split(",") if s]
    bad = [s for s in out if s not in SECTIONS]
    if bad:
        raise ValueError(f"unknown section(s) {', '.join(bad)}; valid: {', '.join(SECTIONS)}")
    return out


def parse_budgets(base: Dict[str, float], items: Sequence[str]) -> Dict[str, float]:
    """``base`` with each SECTION=SECONDS override applied (ValueError if malformed)."""
    out = dict(base)
    for item in items:
        name, _, secs = item.partition("=")
        if name not in SECTIONS or not secs:
            raise ValueError(f"bad --budget {item!r}; use SECTION=SECONDS with SECTION in {', '.join(SECTIONS)}")
        out[name] = float(secs)
    return out


def run_limit(args: argparse.Namespace) -> float:
    """Seconds the whole run may take: ``--max-seconds``, else 510 in full mode (a 10-minute job's
    limit less its start-up and the last row's overrun) and no limit with ``--quick``."""
    if args.max_seconds is not None:
        return args.max_seconds
    return 1e9 if args.quick else 510.0


def environment_info(args: argparse.Namespace, sz: Sizes) -> Dict[str, Any]:
    """Versions, device and options, printed and stored in the JSON's meta."""
    from importlib import metadata

    def version(pkg):
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    dev = jax.devices()[0]
    return dict(jax=jax.__version__, jaxlib=version("jaxlib"), brax=version("brax"),
                mujoco_mjx=version("mujoco-mjx"), playground=version("playground"),
                python=platform.python_version(), platform=dev.platform, device_kind=dev.device_kind,
                device_count=jax.device_count(),
                matmul_precision=str(getattr(jax.config, "jax_default_matmul_precision", None)),
                xla_flags=os.environ.get("XLA_FLAGS", ""), quick=args.quick, repeats=args.repeats,
                sizes=dataclasses.asdict(sz), started=time.strftime("%Y-%m-%d %H:%M:%S"))


def summary_text(report: Report) -> str:
    """Header line, the table, the ours/peer ratio and the shim note (bench.md's text)."""
    meta, cmp = report.meta, report.comparison
    head = (f"jax {meta['jax']}, device {meta['device_kind']} ({meta['platform']}), python {meta['python']}, "
            f"{'QUICK mode (tiny sizes)' if meta['quick'] else 'full sizes'}, {meta['started']}, "
            f"{meta.get('wall_s', 0):.0f} s")
    ratio = (f"ours/peer = {cmp['ratio']:.2f} ({cmp['ours']:,.0f} / {cmp['peer']:,.0f} env-steps/s; "
             f"{cmp['settings']})" if cmp.get("status") == "ok" else f"ours/peer: {cmp.get('status')}")
    notes = [ratio]
    if any(r.get("settings", {}).get("device_put_replicated_shim") for r in report.rows):
        notes.append("peer: jax.device_put_replicated is missing in this JAX; the bench installed a "
                     "single-device shim for brax")
    return "\n".join([head, "", report.table(), ""] + notes)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the selected sections; print the table; write OUT/bench.json and OUT/bench.md."""
    p = parser()
    args = p.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    try:
        sections = parse_sections(args.sections)
        budgets = parse_budgets(QUICK_BUDGETS if args.quick else BUDGETS, args.budget)
        bad = [m for m in methods + (args.e2e_method,) if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {', '.join(bad)}; valid: {', '.join(METHODS)}")
        if args.repeats < 1:
            raise ValueError("--repeats must be >= 1")
        if args.max_seconds is not None and args.max_seconds <= 0:
            raise ValueError("--max-seconds must be > 0")
        sz = sizes_for(args)
        if args.compile_cache:  # off unless asked: the '1st call s' column times the compile
            compile_cache.enable(args.compile_cache)
    except ValueError as e:
        p.error(str(e))  # exits 2
    limit = run_limit(args)
    meta = environment_info(args, sz)
    meta.update(argv=list(argv) if argv is not None else sys.argv[1:], sections=sections, budgets_s=budgets,
                max_seconds=limit, compile_cache=args.compile_cache)
    print(f"jax {meta['jax']} on {meta['device_kind']} ({meta['platform']}), python {meta['python']}, "
          f"{'QUICK (tiny sizes)' if args.quick else 'full sizes'}; sections {', '.join(sections)}", flush=True)
    budget = Budget(budgets, limit, {} if args.quick else FIRST_ROW_ESTIMATE)
    ctx = Ctx(sz, args.repeats, args.quick, methods, args.e2e_method, budget, Report(args.out, meta), SpecCache(),
              args.e2e_variant, args.seed_variants)
    only = [t for t in (args.only or "").split(",") if t]
    items = {s: section_items(ctx, s) for s in sections}
    unknown = sorted(set(only) - {name for its in items.values() for name, _ in its})
    if unknown:
        p.error(f"--only: no row named {', '.join(map(repr, unknown))} in sections {', '.join(sections)}")
    for s in sections:
        run_rows(ctx, s, [it for it in items[s] if not only or it[0] in only])
    ctx.report.comparison = compare_peer(ctx.report.rows, sz, args.e2e_method)
    ctx.report.meta["wall_s"] = time.perf_counter() - ctx.budget.t0
    text = summary_text(ctx.report)
    print("\n" + text, flush=True)
    json_path = ctx.report.save()  # (also the provisional table, replaced next)
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write(text + "\n")
    print(f"wrote {json_path} and {os.path.join(args.out, 'bench.md')}", flush=True)
    return 0
