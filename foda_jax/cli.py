"""Command line: flags -> Config + RunSpec -> driver. Bad input exits 2.

``python -m foda_jax.train --env=pendulum --method=foda --num-seeds=2``.
Comma lists in ``--method``, ``--eta0`` and ``--lfiw-temp`` build a grid of
runs (x seeds) that all share ONE compiled program (a vmap over Hyper).
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import sys
import time
from typing import List, Optional

import jax

from foda_jax.config import LEARNERS, METHODS, Config, ConfigError, default_eta0, hyper_for
from foda_jax.envs import sim_names

PRESETS = {
    # the CPU default: small nets, short run, learns pendulum in minutes
    "cpu": dict(hidden=(64, 64), batch_size=128, buffer_size=100_000, fast_size=1_000,
                warmup_steps=1_000, actor_lr=3e-4, critic_lr=3e-4),
    # SPEC.md defaults (DMC, from the authors' code)
    "paper": dict(hidden=(1024, 1024), batch_size=256, buffer_size=1_000_000, fast_size=10_000,
                  warmup_steps=10_000, actor_lr=3e-4, critic_lr=1e-4),
    # the documented cheaper preset: paper settings with 256x256 networks
    "small": dict(hidden=(256, 256), batch_size=256, buffer_size=1_000_000, fast_size=10_000,
                  warmup_steps=10_000, actor_lr=3e-4, critic_lr=1e-4),
}


def _floats(s: str) -> List[float]:
    try:
        return [float(x) for x in s.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {s!r}")


def _ints(s: str):
    try:
        return tuple(int(x) for x in s.split(",") if x)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {s!r}")


def parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (``--help`` documents every flag)."""
    p = argparse.ArgumentParser(prog="python -m foda_jax.train", description=__doc__,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    a = p.add_argument
    a("--env", default="pendulum", help="task name (see docs/environments.md)")
    a("--method", default="foda", help=f"one of {','.join(METHODS)}, or a comma list (one program)")
    a("--steps", type=int, default=None, help="env steps per run (default: 20000 on builtin tasks, 1M otherwise)")
    a("--num-seeds", type=int, default=1, help="seeds per grid point, vmapped in one program")
    a("--seed", type=int, default=0, help="first seed")
    a("--num-envs", type=int, default=1, help="parallel envs per run")
    a("--updates-per-step", type=float, default=1.0, help="gradient updates per env step")
    a("--preset", choices=sorted(PRESETS), default=None,
      help="size preset (default: cpu for builtin tasks, paper for simulators)")
    a("--hidden", type=_ints, default=None, help="hidden sizes, e.g. 256,256")
    a("--batch-size", type=int, default=None)
    a("--buffer-size", type=int, default=None)
    a("--fast-size", type=int, default=None, help="LFIW fast window K (default buffer/100)")
    a("--warmup", type=int, default=None, help="random-action steps before learning")
    a("--actor-lr", type=float, default=None)
    a("--critic-lr", type=float, default=None, help="also the aux nets' lr")
    a("--gamma", type=float, default=0.99)
    a("--tau", type=float, default=0.005)
    a("--eta0", type=_floats, default=None, help="FoDA eta0, comma list sweeps (default 10, code: 7.5)")
    a("--lfiw-temp", type=_floats, default=[5.0], help="LFIW temperature T, comma list sweeps")
    a("--foda-norm", choices=["paper", "code"], default="paper", help="FoDA eta normalisation")
    a("--backend", default="mjx", help="Brax backend (mjx, generalized, positional, spring)")
    a("--chunk-steps", type=int, default=None, help="env steps per jitted chunk")
    a("--eval-every", type=int, default=None, help="env steps between evaluations")
    a("--eval-episodes", type=int, default=None)
    a("--run-dir", default=None, help="output directory (default runs/<env>-<method>-<time>)")
    a("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR")
    a("--checkpoint-every", type=int, default=None, help="env steps between checkpoints")
    a("--keep", type=int, default=3, help="checkpoints kept")
    a("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(args) -> Config:
    """Build and validate the static Config from parsed flags."""
    methods = args.method.split(",")
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"unknown method {m!r}; valid: {', '.join(METHODS)}")
    if len(methods) > 1 and "per" in methods:
        raise ConfigError("method 'per' changes sampling and cannot share a program with other methods")
    builtin = args.env in ("pendulum", "pointmass")
    preset = dict(PRESETS[args.preset or ("cpu" if builtin else "paper")])
    over = dict(hidden=args.hidden, batch_size=args.batch_size, buffer_size=args.buffer_size,
                fast_size=args.fast_size, warmup_steps=args.warmup, actor_lr=args.actor_lr,
                critic_lr=args.critic_lr)
    preset.update({k: v for k, v in over.items() if v is not None})
    if args.fast_size is None:
        preset["fast_size"] = max(1, preset["buffer_size"] // 100)
    steps = args.steps if args.steps is not None else (20_000 if builtin else 1_000_000)
    learners = frozenset().union(*(LEARNERS[m] for m in methods))
    chunk = args.chunk_steps or max(args.num_envs, min(steps, 1_000 if builtin else 10_000))
    cfg = Config(env=args.env, method=methods[0], total_steps=steps, num_envs=args.num_envs,
                 updates_per_step=args.updates_per_step, gamma=args.gamma, tau=args.tau,
                 foda_norm=args.foda_norm, learners=learners, chunk_steps=chunk,
                 eval_episodes=args.eval_episodes or (5 if builtin else 10),
                 brax_backend=args.backend, **preset)
    return cfg.validate()


def grid(args, cfg: Config):
    """Labels and Hyper points of every run: methods x eta0 x T x seeds."""
    labels, hypers, seeds = [], [], []
    eta0s = args.eta0 or [default_eta0(cfg.foda_norm)]
    for m, e, tmp in itertools.product(cfg_methods(args), eta0s, args.lfiw_temp):
        if m != "foda" and e != eta0s[0]:
            continue  # eta0 only matters for foda
        for s in range(args.num_seeds):
            labels.append({"method": m, "seed": args.seed + s, "eta0": e, "lfiw_temp": tmp})
            hypers.append(hyper_for(m, eta0=e, lfiw_temp=tmp, foda_norm=cfg.foda_norm))
            seeds.append(args.seed + s)
    return labels, hypers, seeds


def cfg_methods(args) -> List[str]:
    return args.method.split(",")


def main(argv: Optional[List[str]] = None) -> int:
    """Parse flags, run, print; one-line errors with exit code 2."""
    args = parser().parse_args(argv)
    try:
        return _main(args)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _main(args) -> int:
    from foda_jax import driver

    if args.num_seeds <= 0:
        raise ConfigError(f"--num-seeds must be positive, got {args.num_seeds}")
    cfg = config_from_args(args)
    labels, hypers, seeds = grid(args, cfg)
    keys = jax.vmap(jax.random.PRNGKey)(jax.numpy.asarray(seeds))
    spec = driver.RunSpec(cfg, labels, driver.stack_hypers(hypers), keys)
    run_dir = args.run_dir or os.path.join(
        "runs", f"{args.env}-{args.method.replace(',', '+')}-{time.strftime('%Y%m%d-%H%M%S')}")
    print(f"{cfg.env}: {len(labels)} run(s) [{args.method}] x {cfg.total_steps} env steps, "
          f"hidden {cfg.hidden}, batch {cfg.batch_size}, devices {jax.devices()[0].platform}; "
          f"logs in {run_dir}")
    try:
        out = driver.run(spec, run_dir, eval_every=args.eval_every or max(cfg.chunk_steps, cfg.total_steps // 20),
                         progress=not args.no_progress)
    except driver.NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    print(f"done in {out['wall_s']:.1f}s, {out['env_steps_per_s']:,.0f} env-steps/s; "
          f"final eval returns {['%.1f' % x for x in out['final_eval']]}")
    return 0
