"""MetaWorld's host step with our contact test against MetaWorld's own, side by side.

``python -m experiments.diagnostics.metaworld_contacts [TASK ...] [--envs N] [--steps S] [--repeats R]``

Builds two ``HostVecEnv(TASK, N, seed=0)`` in this process: one as the host loop
uses it (``foda_jax.envs.metaworld_env.touching_object``, MuJoCo's contact
arrays) and one with MetaWorld's ``SawyerXYZEnv.touching_object`` (a Python loop
over ``data.contact``). Times ``S`` random-action steps of all envs per repeat,
the two in turn after one warm-up each, and prints a Markdown row per task:
the median env-steps/s of each and the median per-repeat ratio. The values are equal
(``tests/test_sim_envs.py::test_touching_object_equals_metaworlds_own``).
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

DEFAULT_TASKS = ("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep", "hammer")


def _timed(env, steps: int, rng: np.random.Generator) -> float:
    """env-steps/s of ``steps`` random-action steps of ``env``."""
    start = time.perf_counter()
    for _ in range(steps):
        env.step(rng.uniform(-1, 1, (env.num_envs, env.act_dim)).astype(np.float32))
    return steps * env.num_envs / (time.perf_counter() - start)


def rates(a, b, steps: int, repeats: int):
    """Median env-steps/s of ``a`` and of ``b``, timed in turn (every other repeat ``b`` first)
    after one warm-up each, and the median of the per-repeat ratios b/a."""
    rng = np.random.default_rng(0)
    _timed(a, steps, rng), _timed(b, steps, rng)
    ra, rb = [], []
    for i in range(repeats):
        for env, out in ((a, ra), (b, rb)) if i % 2 == 0 else ((b, rb), (a, ra)):
            out.append(_timed(env, steps, rng))
    return statistics.median(ra), statistics.median(rb), statistics.median(y / x for x, y in zip(ra, rb))


def main(argv=None) -> int:
    """Print ``| task | MetaWorld's | ours | ratio |`` for each task."""
    from foda_jax.envs.metaworld_env import HostVecEnv

    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.metaworld_contacts")
    p.add_argument("tasks", nargs="*", default=list(DEFAULT_TASKS))
    p.add_argument("--envs", type=int, default=20)
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)
    print("| task | MetaWorld's touching_object, env-steps/s | ours | ratio |\n|---|---|---|---|")
    for task in args.tasks:
        ours, theirs = HostVecEnv(task, args.envs, 0), HostVecEnv(task, args.envs, 0)
        ours.reset(), theirs.reset()
        for env in theirs._vec.envs:
            del env.unwrapped.touching_object  # the instance's override: back to MetaWorld's method
        a, b, ratio = rates(theirs, ours, args.steps, args.repeats)
        print(f"| {task} | {a:,.0f} | {b:,.0f} | {ratio:.2f}x |", flush=True)
        ours.close(), theirs.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
