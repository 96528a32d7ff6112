"""Does the fused MLP kernel pay? It against XLA on the learner's networks, vmapped over runs.

``python -m experiments.fused_mlp_bench [--runs 20] [--obs 24] [--act 6] [--out DIR]``

For the critic (two members, (obs, act) -> 1) and the actor (obs -> 2 act),
256x256, batch 256, vmapped over ``--runs`` runs: microseconds per call of
all runs, for the forward pass alone and for forward plus backward (the
gradient of every layer and of the input), for XLA's own compile of
:func:`foda_jax.fused_mlp.mlp_reference` and for :func:`foda_jax.fused_mlp.mlp`
at several tile, chunk and warp settings. Each row times ``--calls`` calls
chained in one ``lax.scan`` (each call's input depends on the last), twice
untimed, then the median of ``--repeats``; plus the largest difference from
XLA's result. Writes DIR/fused_mlp.json and prints a table. On a CPU the
kernel runs in interpret mode (slow: only a check that the script runs).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import fused_mlp

SETTINGS = ((64, 64, 4), (64, 32, 4), (32, 64, 4), (64, 64, 8), (128, 32, 8), (128, 64, 8))


def _layers(key, runs, members, n_in, hidden, n_out):
    """Random layers with leading [runs, members] axes (members 0: none)."""
    lead = (runs, members) if members else (runs,)
    sizes = ((n_in, hidden), (hidden, hidden), (hidden, n_out))
    keys = jax.random.split(key, 6)
    return tuple((jax.random.normal(keys[2 * i], lead + s) / np.sqrt(s[0]),
                  0.1 * jax.random.normal(keys[2 * i + 1], lead + s[1:])) for i, s in enumerate(sizes))


def _vmapped(fn, members):
    """fn(layers, x) [B, in] -> [B, out], vmapped over members (sharing x) and over runs."""
    inner = jax.vmap(fn, in_axes=(0, None)) if members else fn
    return jax.vmap(inner)


def _program(fn, members, calls, grad):
    """A jitted chain of ``calls`` forward (or forward + backward) passes over all runs."""
    f = _vmapped(fn, members)

    def step(x, layers):
        if not grad:
            return x + 1e-6 * jnp.mean(f(layers, x)), None
        loss = lambda lay, x: jnp.sum(jnp.sin(f(lay, x)))  # noqa: E731
        g_layers, g_x = jax.grad(loss, argnums=(0, 1))(layers, x)
        return x + 1e-6 * g_x + 1e-9 * sum(jnp.sum(g) for g in jax.tree_util.tree_leaves(g_layers)), None

    return jax.jit(lambda x, layers: jax.lax.scan(lambda c, _: step(c, layers), x, None, length=calls)[0])


def time_row(fn, layers, x, members, calls, grad, repeats):
    """(median µs per call, first call's seconds, final x) of one program."""
    prog = _program(fn, members, calls, grad)
    t0 = time.perf_counter()
    out = jax.block_until_ready(prog(x, layers))
    first = time.perf_counter() - t0
    jax.block_until_ready(prog(x, layers))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(prog(x, layers))
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times) / calls, first, out


def bench(args) -> list:
    """Every (network, pass, variant) row as a dict."""
    interpret = jax.default_backend() != "gpu"
    nets = {"critic": (2, args.obs + args.act, 1), "actor": (0, args.obs, 2 * args.act)}
    rows = []
    for name, (members, n_in, n_out) in nets.items():
        layers = _layers(jax.random.PRNGKey(0), args.runs, members, n_in, args.hidden, n_out)
        x = jax.random.normal(jax.random.PRNGKey(1), (args.runs, args.batch, n_in))
        for grad in (False, True):
            base_us, base_first, base = time_row(fused_mlp.mlp_reference, layers, x, members,
                                                 args.calls, grad, args.repeats)
            rows.append(dict(net=name, grad=grad, variant="xla", us=base_us, first_s=base_first,
                             speedup=1.0, max_diff=0.0))
            print(rows[-1], flush=True)
            for tile, chunk, warps in args.settings:
                fn = lambda lay, x, t=tile, c=chunk, w=warps: fused_mlp.mlp(  # noqa: E731
                    lay, x, tile=t, chunk=c, interpret=interpret, num_warps=w)
                try:
                    us, first, out = time_row(fn, layers, x, members, args.calls, grad, args.repeats)
                except Exception as e:  # a setting Triton cannot compile is a row, not a stop
                    rows.append(dict(net=name, grad=grad, variant=f"fused t{tile} c{chunk} w{warps}",
                                     error=f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"))
                    print(rows[-1], flush=True)
                    continue
                rows.append(dict(net=name, grad=grad, variant=f"fused t{tile} c{chunk} w{warps}", us=us,
                                 first_s=first, speedup=base_us / us,
                                 max_diff=float(jnp.max(jnp.abs(out - base)))))
                print(rows[-1], flush=True)
    return rows


def main(argv=None) -> None:
    """Parse flags, run :func:`bench`, write DIR/fused_mlp.json."""
    p = argparse.ArgumentParser(prog="python -m experiments.fused_mlp_bench", description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--obs", type=int, default=24)
    p.add_argument("--act", type=int, default=6)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--calls", type=int, default=200)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="one setting, few calls (a CPU check)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    args.settings = SETTINGS[:1] if args.quick else SETTINGS
    if args.quick:
        args.calls, args.repeats = 2, 1
    rows = bench(args)
    info = dict(device=str(jax.devices()[0]), jax=jax.__version__, args={k: v for k, v in vars(args).items()
                                                                        if k != "settings"}, rows=rows)
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "fused_mlp.json"), "w") as f:
            json.dump(info, f, indent=1)
    for r in rows:
        cell = r.get("error") or f"{r['us']:.1f} µs  {r['speedup']:.2f}x  diff {r['max_diff']:.1e}"
        print(f"{r['net']:6s} {'fwd+bwd' if r['grad'] else 'fwd':7s} {r['variant']:20s} {cell}")


if __name__ == "__main__":
    main()
