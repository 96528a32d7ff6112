"""The host loop with its runs in two halves against all runs at once, side by side.

``python -m experiments.diagnostics.host_halves [--task T] [--runs R] [--envs E] [--steps S]
[--workers W] [--hidden H] [--buffer-size B] [--rounds N] [--env-iters I]``

Trains ``R`` sac runs of ``E`` MetaWorld envs each to ``S`` env steps (warm-up a
fifth of them) in ``W`` worker processes, ``N`` rounds of two modes in turn:
``halves`` (the host loop's default with worker processes: the workers step one
half's envs while the learner updates the other half) and ``serial`` (every
iteration steps all envs, then waits for the learner). The envs are laid out for
halves in both modes, so only the schedule differs. Prints each run's steady
env-steps/s (compiles left out) and the median of each mode. The two train the
same runs to float rounding (``tests/test_host_loop.py``). First it times the
workers alone (``envs``: ``I`` iterations of random actions, all envs sent at
once, no learner), the ceiling either mode can reach.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile

from foda_jax import flag_types


def rate(task: str, runs: int, envs: int, steps: int, workers: int, hidden: tuple, buffer: int, halves: bool) -> float:
    """Steady env-steps/s of one host-loop run in the mode ``halves`` (True) or serial."""
    from foda_jax.config import Config
    from foda_jax.runner import host_loop, spec as spec_mod
    from foda_jax.runner.options import RunOptions

    cfg = Config(env=task, method="sac", total_steps=steps, num_envs=envs, warmup_steps=steps // 5,
                 hidden=hidden, batch_size=256 if hidden[0] >= 256 else 64, buffer_size=buffer,
                 fast_size=min(10_000, buffer // 10))
    spec = spec_mod.run_spec(cfg, spec_mod.labels(["sac"], [10.0], [5.0], list(range(runs))))
    original = host_loop.HostSource.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self.halves = self.halves and halves
    host_loop.HostSource.__init__ = init
    try:
        options = RunOptions(chunk_steps=steps // 5, eval_every=10**12, eval_episodes=1, progress=False,
                             workers=workers)
        out = host_loop.run(spec, tempfile.mkdtemp(), options, log=lambda *a: None)
    finally:
        host_loop.HostSource.__init__ = original
    return float(out.get("steady_env_steps_per_s") or out["env_steps_per_s"])


def env_rate(task: str, runs: int, envs: int, workers: int, iters: int) -> float:
    """Env-steps/s of the training envs of ``runs`` x ``envs`` stepped in ``workers`` processes
    alone (uniform random actions, every env sent at once), after one untimed iteration."""
    import time

    import numpy as np

    from foda_jax.config import Config
    from foda_jax.runner import host_loop, spec as spec_mod

    cfg = Config(env=task, method="sac", num_envs=envs)
    spec = spec_mod.run_spec(cfg, spec_mod.labels(["sac"], [10.0], [5.0], list(range(runs))))
    length = 500
    group = host_loop._worker_envs(spec, envs, length, workers, 0, halves=True)
    try:
        obs = group.reset()
        rng = np.random.default_rng(0)
        act_dim = 4  # every MetaWorld task: 3 for the hand, 1 for the gripper
        group.step([rng.uniform(-1, 1, (envs, act_dim)) for _ in obs])
        t0 = time.perf_counter()
        for _ in range(iters):
            group.step([rng.uniform(-1, 1, (envs, act_dim)) for _ in obs])
        return runs * envs * iters / (time.perf_counter() - t0)
    finally:
        group.close()


def main(argv=None) -> int:
    """Print each round's rates and the medians."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.host_halves")
    p.add_argument("--task", default="stick-push")
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=4000, help="env steps per run")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--hidden", type=flag_types.integer_list, default=(64, 64))
    p.add_argument("--buffer-size", type=int, default=8000, help="replay slots per run (a multiple of --envs)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--env-iters", type=int, default=50, help="iterations of the workers alone (0: skip)")
    args = p.parse_args(argv)
    if args.env_iters:
        r = env_rate(args.task, args.runs, args.envs, args.workers, args.env_iters)
        print(f"envs alone: {r:,.0f} env-steps/s", flush=True)
    got = {"serial": [], "halves": []}
    for _ in range(args.rounds):
        for mode in got:
            r = rate(args.task, args.runs, args.envs, args.steps, args.workers, args.hidden, args.buffer_size,
                     mode == "halves")
            got[mode].append(r)
            print(f"{mode}: {r:,.0f} steady env-steps/s", flush=True)
    med = {m: statistics.median(v) for m, v in got.items()}
    print(f"median: serial {med['serial']:,.0f}, halves {med['halves']:,.0f} ({med['halves'] / med['serial']:.2f}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
