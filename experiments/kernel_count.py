"""Count the kernels of one compiled learn step, and what its bookkeeping costs.

    python -m experiments.kernel_count [--methods sac,foda] [--hidden 256,256] [--peer] [--out OUT]

For each method this compiles ``train.learn`` (batch 256, one unbatched run,
on whatever device JAX has) in several ways and counts, in the optimised HLO,
the instructions that become kernels or library calls: ``fusion``,
``custom-call`` (cuBLAS on a GPU), ``dot`` (a matmul left unfused) and
``reduce``:

* ``full``: the step as the trainer runs it (new state and metrics);
* ``state``: the new state only (the metrics' reductions are dead code);
* ``bare``: the new state without the ``nonfinite`` bits as well;
* ``flat``: ``full`` with ``flat_adam`` (the CLI's GPU default);
* ``apart``: ``full`` with the twin critics as two networks (``critics_apart``,
  the CLI's CPU default; the other variants batch them as one ensemble);
* ``rows``: ``full`` with merged forwards (``merge_rows``);
* ``flat-rows``: ``full`` with both (the CLI's GPU defaults).

``--peer`` adds a row ``brax sac`` (variant ``peer``): one update of Brax's SAC
(``experiments.cpu_pieces.brax_sac_step``: its alpha, critic and actor
updates and Polyak step, losses returned) at the same sizes and task dims,
so the two learners' compiled programs can be compared op for op.

At one seed and 16 envs the GPU is bound by launches (docs/performance.md),
so these counts, not the flops, price the update. Writes ``OUT/kernels.md``
and ``OUT/kernels.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp

from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import METHODS, Config, hyper_for
from foda_jax.flags import HelpFormatter

OPS = ("fusion", "custom-call", "dot", "reduce")
VARIANTS = ("full", "state", "bare", "flat", "apart", "rows", "flat-rows")


def count_ops(hlo_text: str) -> Dict[str, int]:
    """Number of instructions of each kind in :data:`OPS` in an HLO module's text."""
    lines = hlo_text.splitlines()
    return {op: sum(f" {op}(" in line for line in lines) for op in OPS}


def learn_variant(agent, variant: str):
    """``state -> outputs`` of one learn step, for a :data:`VARIANTS` entry."""
    def f(st):
        new, metrics = train.learn(agent, st, jnp.zeros((agent.cfg.num_envs,), jnp.int32))
        if variant in ("full", "flat", "apart", "rows", "flat-rows"):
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
                     batch_size=batch, fast_size=batch, hidden=tuple(hidden), flat_adam=v.startswith("flat"),
                     critics_apart=v == "apart", merge_rows=v.endswith("rows"))
        agent = build(cfg)
        st = train.init_state(agent, jax.random.PRNGKey(0), hyper_for(method))
        out[v] = count_ops(jax.jit(learn_variant(agent, v)).lower(st).compile().as_text())
    return out


def count_peer(hidden: Sequence[int], batch: int = 256) -> Dict[str, int]:
    """Op counts of one compiled update of Brax's SAC on batch ``batch``, the dims of
    :func:`count_method`'s task (pendulum)."""
    from experiments import cpu_pieces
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
    p = argparse.ArgumentParser(prog="python -m experiments.kernel_count", description=__doc__.split("\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--methods", default="sac,foda", help="comma list of methods to count")
    p.add_argument("--hidden", default="256,256", help="hidden sizes of the networks")
    p.add_argument("--peer", action="store_true",
                   help="also count one update of Brax's SAC (row 'brax sac', variant peer)")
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
    text = report(counts, hidden)
    print(text)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "kernels.md"), "w") as f:
            f.write(text)
        with open(os.path.join(args.out, "kernels.json"), "w") as f:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, hidden=hidden,
                           counts=counts), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
