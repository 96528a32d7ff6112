"""Count the kernels of one compiled learn step, and what its bookkeeping costs.

    python -m experiments.diagnostics.kernel_count [--methods sac,foda] [--hidden 256,256] [--peer] [--loop] [--out OUT]

For each method this compiles ``train.learn`` (batch 256, one unbatched run,
on whatever device JAX has) in several ways and counts, in the optimised HLO,
the instructions that become kernels or library calls: ``fusion``,
``custom-call`` (cuBLAS on a GPU), ``dot`` (a matmul left unfused) and
``reduce``:

* ``full``: the step as the trainer runs it (new state and metrics);
* ``state``: the new state only (the metrics' reductions are dead code);
* ``bare``: the new state without the ``nonfinite`` bits as well;
* ``flat``: ``full`` with ``flat_adam`` (the CLI's GPU default).

``--peer`` adds a row ``brax sac`` (variant ``peer``): one update of Brax's SAC
(``experiments.diagnostics.cpu_pieces.brax_sac_step``: its alpha, critic and actor
updates and Polyak step, losses returned) at the same sizes and task dims,
so the two learners' compiled programs can be compared op for op.

``--loop`` counts what one update costs inside an iteration of 16 (the
pieces ``ours learner`` and ``brax learner`` of ``experiments.diagnostics.cpu_pieces``,
pendulum's dims, 200,000-slot buffer): the body of each program's update
loop, every instruction that runs (``ops``: all but parameters, tuples,
their elements, constants and bitcasts), and of those the fusions, dots
and copies. Work done once per iteration (Brax's one sample of 16 x 256
rows) is outside the body; ours draws each update's rows inside it.

At one seed and 16 envs the GPU is bound by launches (docs/performance.md),
so these counts, not the flops, price the update. Writes ``OUT/kernels.md``
and ``OUT/kernels.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
from typing import Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp

from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import METHODS, Config, hyper_for
from foda_jax.flags import HelpFormatter
from foda_jax.layout import Layout

OPS = ("fusion", "custom-call", "dot", "reduce")
FREE = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")  # no work when the program runs
VARIANTS = ("full", "state", "bare", "flat")


def count_ops(hlo_text: str) -> Dict[str, int]:
    """Number of instructions of each kind in :data:`OPS` in an HLO module's text."""
    lines = hlo_text.splitlines()
    return {op: sum(f" {op}(" in line for line in lines) for op in OPS}


def computations(hlo_text: str) -> Dict[str, List[str]]:
    """{computation name: its instruction lines} of an HLO module's text."""
    comps: Dict[str, List[str]] = {}
    cur: Optional[List[str]] = None
    for line in hlo_text.splitlines():
        head = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if head:
            cur = comps.setdefault(head.group(1), [])
        elif cur is not None and line.startswith("  "):
            cur.append(line)
    return comps


def loop_body_ops(hlo_text: str) -> Dict[str, int]:
    """Op counts of one trip of the module's update loop: the body of the ``while`` whose
    body holds the most dots. ``ops``: its instructions with a one-array result but
    :data:`FREE` ones (nested loops and other tuple-valued instructions are not counted); then its
    ``fusion``, ``dot`` and ``copy`` instructions; ``fusion_bytes``: the bytes every fusion of it
    writes, tuple-valued ones included (their result shapes summed)."""
    comps = computations(hlo_text)
    bodies = [m.group(1) for lines in comps.values() for line in lines if " while(" in line
              for m in [re.search(r"body=%?([\w.\-]+)", line)] if m]
    if not bodies:
        raise ValueError("no while loop in the module")
    body = max(bodies, key=lambda b: sum(" dot(" in line for line in comps.get(b, [])))
    ops = [m.group(1) for line in comps[body] for m in [re.search(r"= \S+ ([\w\-]+)\(", line)] if m]
    shaped = [m.groups() for line in comps[body] for m in [re.search(r"= (.*?) ([\w\-]+)\(", line)] if m]
    return dict(ops=sum(op not in FREE for op in ops), fusion=ops.count("fusion"), dot=ops.count("dot"),
                copy=ops.count("copy"), fusion_bytes=sum(shape_bytes(s) for s, op in shaped if op == "fusion"))


DTYPE_BYTES = {"pred": 1, "s8": 1, "u8": 1, "f16": 2, "bf16": 2, "s16": 2, "u16": 2, "f64": 8, "s64": 8, "u64": 8}


def shape_bytes(shape: str) -> int:
    """Bytes of an HLO result shape, e.g. ``"(f32[2,3]{1,0}, s32[])"`` -> 28 (4-byte types unless
    :data:`DTYPE_BYTES` says otherwise)."""
    total = 0
    for dtype, dims in re.findall(r"\b([a-z]+\d*)\[([\d,]*)\]", shape):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * DTYPE_BYTES.get(dtype, 4)
    return total


def count_loops(peer: bool) -> Dict[str, Dict[str, int]]:
    """{learner: :func:`loop_body_ops`} of ``experiments.diagnostics.cpu_pieces``' 16-update learners
    (one iteration per call): ours, and with ``peer`` Brax's."""
    from experiments.diagnostics import cpu_pieces
    pieces = {"ours sac": cpu_pieces.our_learner}
    if peer:
        pieces["brax sac"] = cpu_pieces.brax_learner
    out = {}
    for name, make in pieces.items():
        f, state = make(1)
        out[name] = loop_body_ops(f.lower(state).compile().as_text())
    return out


def loop_report(loops: Dict[str, Dict[str, int]]) -> str:
    """The Markdown table of :func:`count_loops`' counts."""
    lines = ["", "One update inside an iteration of 16 (the update loop's body):", "",
             "| learner | ops | fusion | dot | copy | fusions write (MB) |", "|---|---|---|---|---|---|"]
    lines += [f"| {n} | {c['ops']} | {c['fusion']} | {c['dot']} | {c['copy']} | {c['fusion_bytes'] / 1e6:.2f} |"
              for n, c in loops.items()]
    return "\n".join(lines) + "\n"


def learn_variant(agent, variant: str):
    """``state -> outputs`` of one learn step, for a :data:`VARIANTS` entry."""
    def f(st):
        new, metrics = train.learn(agent, st, jnp.zeros((agent.cfg.num_envs,), jnp.int32))
        if variant in ("full", "flat"):
            return new, metrics
        if variant == "state":
            return new
        return new.replace(nonfinite=st.nonfinite)
    return f


def count_method(method: str, hidden: Sequence[int], batch: int = 256) -> Dict[str, Dict[str, int]]:
    """{variant: op counts} of ``method``'s compiled learn step."""
    out = {}
    for v in VARIANTS:
        cfg = Config(method=method, env="pendulum", num_envs=1, warmup_steps=0, buffer_size=4 * batch,
                     batch_size=batch, fast_size=batch, hidden=tuple(hidden))
        agent = build(cfg, layout=Layout(flat_adam=v == "flat"))
        st = train.init_state(agent, jax.random.PRNGKey(0), hyper_for(method))
        out[v] = count_ops(jax.jit(learn_variant(agent, v)).lower(st).compile().as_text())
    return out


def count_peer(hidden: Sequence[int], batch: int = 256) -> Dict[str, int]:
    """Op counts of one compiled update of Brax's SAC on batch ``batch``, the dims of
    :func:`count_method`'s task (pendulum)."""
    from experiments.diagnostics import cpu_pieces
    spec = build(Config(method="sac", env="pendulum")).spec
    sgd, carry = cpu_pieces.brax_sac_step(spec.obs_dim, spec.act_dim, hidden)
    rows = cpu_pieces.brax_transitions(batch, spec.obs_dim, spec.act_dim, carry[1])
    return count_ops(jax.jit(lambda c, t: sgd(c, t)[0]).lower(carry, rows).compile().as_text())


def report(counts: Dict[str, Dict[str, Dict[str, int]]], hidden: Sequence[int]) -> str:
    """The Markdown table of ``counts`` ({method: {variant: ops}})."""
    lines = [f"# Kernels of one learn step ({jax.devices()[0].device_kind}, jax {jax.__version__}, "
             f"hidden {'x'.join(map(str, hidden))}, batch 256)", "",
             "| method | variant | " + " | ".join(OPS) + " |", "|---|---|" + "---|" * len(OPS)]
    for m, per in counts.items():
        for v, ops in per.items():
            lines.append(f"| {m} | {v} | " + " | ".join(str(ops[o]) for o in OPS) + " |")
    return "\n".join(lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point; exit 2 on an unknown method."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.kernel_count",
                                description=__doc__.split("\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--methods", default="sac,foda", help="comma list of methods to count")
    p.add_argument("--hidden", default="256,256", help="hidden sizes of the networks")
    p.add_argument("--peer", action="store_true",
                   help="also count one update of Brax's SAC (row 'brax sac', variant peer)")
    p.add_argument("--loop", action="store_true",
                   help="also count one update inside an iteration of 16 updates (ours; with --peer, Brax's)")
    p.add_argument("--out", default=None, help="also write OUT/kernels.json and OUT/kernels.md")
    args = p.parse_args(argv)
    methods: List[str] = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        print(f"error: unknown method {bad[0]!r}; valid: {', '.join(METHODS)}", file=sys.stderr)
        return 2
    hidden = [int(h) for h in args.hidden.split(",")]
    counts = {m: count_method(m, hidden) for m in methods}
    if args.peer:
        counts["brax sac"] = {"peer": count_peer(hidden)}
    loops = count_loops(args.peer) if args.loop else {}
    text = report(counts, hidden) + (loop_report(loops) if loops else "")
    print(text)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "kernels.md"), "w") as f:
            f.write(text)
        with open(os.path.join(args.out, "kernels.json"), "w") as f:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, hidden=hidden,
                           counts=counts, loops=loops), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
