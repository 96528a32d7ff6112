"""XLA's GPU command-buffer scheduling, serial against concurrent, on the many-run learner.

``python -m experiments.diagnostics.schedule_check [--method foda] [--seeds 20] [--repeats 5] [--calls 2]``

Builds the learner of ``--seeds`` vmapped runs (256x256, batch 256, a
prefilled buffer of 2^17 slots per run, the last update's metrics; the
benchmark's ``seeds`` rows) twice: with XLA's default command-buffer mode,
and with ``Layout.concurrent_kernels`` (``xla_gpu_command_buffer_scheduling_mode
= CONCURRENT``: independent kernels of an update overlap inside its CUDA
graph). For each it prints

* updates/s summed over the runs (median and range of ``--repeats`` timed
  calls of 200 updates, after two untimed ones);
* the compiled program's temporary memory (XLA's memory analysis);
* the state after ``--calls`` calls from the same initial state, twice,
  compared (``experiments.diagnostics.determinism.compare_states``): does each mode
  repeat itself bit for bit, and do the two modes compute the same bits
  (else the largest difference).

On a CPU the option changes nothing (no command buffers): both modes must
agree bit for bit there, which the test suite checks.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from typing import Any, Dict, List

import jax

from experiments import bench
from experiments.diagnostics.determinism import compare_states
from foda_jax.agent import build
from foda_jax.config import METHODS

MODES = {"serial": False, "concurrent": True}  # row name -> Layout.concurrent_kernels


def check_mode(method: str, seeds: int, concurrent: bool, sz: bench.Sizes, repeats: int, calls: int) -> Dict:
    """One mode's row: {'rate', 'range', 'temp_mib', 'finals'} (see the module docstring; ``finals``:
    the two final states, host copies)."""
    cfg = bench.learner_config(method, sz.hiddens[0], sz, sz.seed_buffer, "last")
    layout = dataclasses.replace(bench.variant_layout("last"), concurrent_kernels=concurrent)
    agent = build(cfg, bench.synthetic_spec(), layout)
    init, run = bench.learner_programs(agent, sz.seed_updates_per_call, seeds)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    run = run.lower(init(keys)).compile()  # compiled once: its memory analysis, then every call
    mem = run.memory_analysis()
    temp_mib = None if mem is None else mem.temp_size_in_bytes / 2**20
    finals: List[Any] = []
    for _ in range(2):  # the same initial state twice: does the mode repeat itself?
        state = init(keys)
        for _ in range(calls):
            state = run(state)[0]
        finals.append(jax.device_get(state))
    _, _, times = bench.measure(run, init(keys), repeats)
    rates = [sz.seed_updates_per_call * seeds / t for t in times]
    return dict(rate=statistics.median(rates), range=(min(rates), max(rates)), temp_mib=temp_mib, finals=finals)


def report(rows: Dict[str, Dict], method: str, seeds: int) -> str:
    """The Markdown table of :func:`check_mode`'s rows and the bit-for-bit verdicts."""
    lines = [f"{method}, {seeds} runs vmapped, {jax.devices()[0].device_kind} (jax {jax.__version__})", "",
             "| mode | updates/s | range | temp MiB |", "|---|---|---|---|"]
    for name, r in rows.items():
        temp = "n/a" if r["temp_mib"] is None else f"{r['temp_mib']:.1f}"
        lines.append(f"| {name} | {r['rate']:,.0f} | {r['range'][0]:,.0f}..{r['range'][1]:,.0f} | {temp} |")
    lines.append("")
    pairs = [(f"{name} repeats itself bit for bit", r["finals"][0], r["finals"][1]) for name, r in rows.items()]
    if len(rows) == 2:
        a, b = rows.values()
        pairs.append(("the two modes agree bit for bit", a["finals"][0], b["finals"][0]))
    for label, x, y in pairs:
        c = compare_states(x, y)
        lines.append(f"{label}: " + ("yes" if c["identical"] else
                                     f"no ({c['leaves_differing']} leaves, max |diff| {c['max_abs_diff']:.3g})"))
    if len(rows) == 2:
        lines.append(f"concurrent / serial: {b['rate'] / a['rate']:.2f}x")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.schedule_check",
                                description=__doc__.split("\n")[0])
    p.add_argument("--method", choices=METHODS, default="foda")
    p.add_argument("--seeds", type=int, default=20, help="runs vmapped in the learner")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per mode")
    p.add_argument("--calls", type=int, default=2, help="calls (200 updates each) before each digest")
    p.add_argument("--quick", action="store_true", help="the benchmark's quick sizes (tiny nets; CPU tests)")
    args = p.parse_args(argv)
    if min(args.seeds, args.repeats, args.calls) < 1:
        p.error("--seeds, --repeats and --calls must be >= 1")
    sz = bench.QUICK if args.quick else bench.FULL
    rows = {name: check_mode(args.method, args.seeds, on, sz, args.repeats, args.calls) for name, on in MODES.items()}
    sys.stdout.write(report(rows, args.method, args.seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
