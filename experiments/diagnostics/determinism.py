"""Is the simulator bit-reproducible here? One compiled program, run again from the same start.

``python -m experiments.diagnostics.determinism --env cheetah-run --num-envs 1600 --steps 200``
jits ``steps`` wrapped ``batch_step`` calls of ``num_envs`` envs in a scan
(uniform random actions in [-1, 1] from a carried key: the ``uniform`` sim
row of ``experiments.bench``), runs that one executable ``--repeats`` times
from the same reset state and key, and compares every leaf of each final
state (and the summed reward) with the first call's: bit for bit, or equal
in value with NaNs in the same places (``compare_states``). On a GPU
compare a process with ``XLA_FLAGS=--xla_gpu_deterministic_ops=true`` against
one without: the flag asks XLA for deterministic kernels, and the seconds
per call say what it costs. Prints one line per call; ``--out DIR`` also
writes ``DIR/determinism.json``. Exit 0 when it ran (identical or not: the
answer is the data), 2 on bad input.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench import SpecCache, sim_body
from foda_jax.envs import wrapper


def compare_states(a: Any, b: Any) -> Dict[str, Any]:
    """``{identical, max_abs_diff, leaves_differing}`` of two pytrees of arrays of equal structure.

    ``identical``: every leaf equal bit for bit, or equal in value with NaNs
    in the same places (so -0.0 equals 0.0, and NaN payloads are not
    compared); ``max_abs_diff``: the largest |a - b| over the
    floating leaves (0.0 when identical); ``leaves_differing``: how many
    leaves are not identical.
    """
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    if len(la) != len(lb):
        raise ValueError(f"the two states have {len(la)} and {len(lb)} leaves")
    worst, differing = 0.0, 0
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape or x.dtype != y.dtype:
            raise ValueError(f"leaf mismatch: {x.shape} {x.dtype} against {y.shape} {y.dtype}")
        if x.dtype.kind == "f":
            same = np.array_equal(_bytes(x), _bytes(y)) or np.array_equal(x, y, equal_nan=True)
            if x.size and not same:
                worst = max(worst, float(np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
        else:
            same = np.array_equal(x, y)
        differing += int(not same)
    return dict(identical=differing == 0, max_abs_diff=worst, leaves_differing=differing)


def _bytes(x: np.ndarray) -> np.ndarray:
    """The raw bytes of an array, flat (0-d arrays too)."""
    return np.ascontiguousarray(x).reshape(-1).view(np.uint8)


def run(env: str, num_envs: int, steps: int, repeats: int) -> Dict[str, Any]:
    """Step ``num_envs`` envs of ``env`` for ``steps`` steps ``repeats`` times; the JSON-able report.

    ``calls`` lists, per call after the first, whether its final state and
    reward total equal the first call's (``compare_states``) and its
    seconds; ``first_call_s`` includes the compile.
    """
    spec = SpecCache().get(env)
    body = sim_body(spec, num_envs, "uniform")
    program = jax.jit(lambda carry: jax.lax.scan(body, carry, None, length=steps)[0])
    es = jax.jit(lambda k: wrapper.batch_reset(spec, k, num_envs))(jax.random.PRNGKey(0))
    start = (es, jnp.zeros((), jnp.float32), jax.random.PRNGKey(1))
    t0 = time.perf_counter()
    first = jax.block_until_ready(program(start))
    first_s = time.perf_counter() - t0
    calls: List[Dict[str, Any]] = []
    for i in range(1, repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(program(start))
        row = dict(call=i, seconds=time.perf_counter() - t0, **compare_states(first, out))
        calls.append(row)
    dev = jax.devices()[0]
    return dict(env=env, family=spec.family, num_envs=num_envs, steps=steps, repeats=repeats,
                device=getattr(dev, "device_kind", str(dev)), platform=dev.platform, jax=jax.__version__,
                xla_flags=os.environ.get("XLA_FLAGS", ""), first_call_s=first_s,
                reward_total=float(first[1]), calls=calls,
                all_identical=all(c["identical"] for c in calls))


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments.diagnostics.determinism``."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.determinism",
                                description=__doc__.split("\n")[0])
    p.add_argument("--env", default="cheetah-run", help="any env name of foda_jax (default cheetah-run)")
    p.add_argument("--num-envs", type=int, default=1600, help="envs stepped at once (default 1600: 20 runs x 80)")
    p.add_argument("--steps", type=int, default=200, help="steps per call (default 200)")
    p.add_argument("--repeats", type=int, default=3, help="calls of the one program, the first the reference")
    p.add_argument("--out", default=None, help="also write OUT/determinism.json")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the check; print one line per call. 0 when it ran, 2 on bad input."""
    args = parser().parse_args(argv)
    if min(args.num_envs, args.steps) < 1 or args.repeats < 2:
        print("determinism: --num-envs and --steps must be >= 1 and --repeats >= 2", file=sys.stderr)
        return 2
    try:
        report = run(args.env, args.num_envs, args.steps, args.repeats)
    except (KeyError, ValueError) as e:
        print(f"determinism: {e}", file=sys.stderr)
        return 2
    print(f"{report['env']} n={report['num_envs']} x {report['steps']} steps on {report['device']} "
          f"(XLA_FLAGS={report['xla_flags'] or 'none'}): first call {report['first_call_s']:.1f} s")
    for c in report["calls"]:
        print(f"  call {c['call']}: {'identical' if c['identical'] else 'DIFFERENT'} to the first "
              f"({c['leaves_differing']} leaves differ, max |diff| {c['max_abs_diff']:.3g}), {c['seconds']:.3f} s")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "determinism.json"), "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
