"""Command line: flags -> Config + RunSpec -> driver. Bad input exits 2.

``python -m foda_jax.train --env=pendulum --method=foda --num-seeds=2``.
Comma lists in ``--method``, ``--eta0`` and ``--lfiw-temp`` build a grid of
runs (x seeds) that all share ONE compiled program (a vmap over Hyper).
``--resume RUN_DIR`` continues a run from its newest checkpoint
(docs/runs.md). Exit codes: 0 done, 2 bad input (flags, run directory,
checkpoint), 3 stopped on a non-finite loss, 130 interrupted.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import itertools
import os
import sys
import time
from typing import List, Optional

import jax

from foda_jax import compile_cache, sharding
from foda_jax.config import (LEARNERS, MATMUL_DTYPES, METHODS, RESUMABLE_FIELDS, Config, ConfigError,
                             changed_fields, check_limits, default_eta0, hyper_for)

EXIT_OK, EXIT_BAD_INPUT, EXIT_NONFINITE, EXIT_INTERRUPTED = 0, 2, 3, 130
CHECKPOINT_CHUNKS = 5  # default --checkpoint-every: this many chunks
# Flags a --resume may give besides the resumable Config fields (docs/runs.md).
RESUME_OPTIONS = ("resume", "resume_step", "run_dir", "eval_every", "checkpoint_every", "keep", "devices",
                  "no_progress", "compile_cache", "host_workers")
# Flags of the Config fields a resumed run may change (config.RESUMABLE_FIELDS).
RESUMABLE_FLAGS = {"steps": "total_steps", "chunk_steps": "chunk_steps", "eval_episodes": "eval_episodes",
                   "debug_nan_at_step": "debug_nan_at_step", "update_unroll": "update_unroll",
                   "sample_ahead": "sample_ahead"}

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


def add_speed_flags(p: argparse.ArgumentParser) -> None:
    """The speed options (train, compare, sensitivity): --flat-adam, --matmul-dtype, --update-unroll,
    --sample-ahead."""
    a = p.add_argument
    a("--flat-adam", action=argparse.BooleanOptionalAction, default=None,
      help="Adam over raveled parameters (same maths, fewer kernels); unset: on where JAX's backend is "
           "a GPU (FoDA trained 6.6%% faster on an H100), off on the CPU (slower there), docs/performance.md")
    a("--matmul-dtype", choices=list(MATMUL_DTYPES), default="float32",
      help="dtype of the networks' matmuls (bfloat16: bf16 matmuls, float32 parameters and losses)")
    a("--update-unroll", type=int, default=1, metavar="N",
      help="unroll the scan over an iteration's gradient updates N times (same maths, fewer loop trips; "
           "may change on --resume; N=16 ran 2.9x slower on an H100, docs/performance.md)")
    a("--sample-ahead", action="store_true",
      help="draw and gather an iteration's minibatches before its updates (same batches and results; "
           "not with PER; may change on --resume; 2-7%% slower on an H200 at 16 updates per iteration, "
           "docs/performance.md)")


def flat_adam_default(flag: Optional[bool]) -> bool:
    """``--flat-adam`` / ``--no-flat-adam`` as given, else on iff JAX's default backend is a GPU."""
    return flag if flag is not None else jax.default_backend() == "gpu"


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
    add_speed_flags(p)
    a("--chunk-steps", type=int, default=None, help="env steps per jitted chunk")
    a("--eval-every", type=int, default=None, help="env steps between evaluations")
    a("--eval-episodes", type=int, default=None)
    a("--run-dir", default=None, help="output directory (default runs/<env>-<method>-<time>)")
    a("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR (docs/runs.md)")
    a("--resume-step", type=int, default=None, metavar="ENV_STEP",
      help="with --resume: continue from this checkpoint instead of the newest "
           "(newer ones are moved to RUN_DIR/discarded/)")
    a("--checkpoint-every", type=int, default=None,
      help=f"env steps between checkpoints (default {CHECKPOINT_CHUNKS} chunks; 0: only at the end)")
    a("--keep", type=int, default=3, help="checkpoints kept")
    a("--no-progress", action="store_true", help="no progress bar")
    a("--compile-cache", default=None, metavar="DIR",
      help="XLA compilation cache ('off' to disable; default $JAX_COMPILATION_CACHE_DIR or ~/.cache/foda_jax/xla)")
    a("--host-workers", type=int, default=None, metavar="N",
      help="MetaWorld: step the runs' envs in N worker processes (default: one per run up to the CPU count; "
           "0: in this process; same results)")
    a("--devices", type=sharding.parse_devices, default="all",
      help="shard the runs over 'all' local devices (as many as divide the runs) or the first N (docs/scaling.md)")
    # test hook (docs/runs.md): NaN rewards from this env step on
    a("--debug-nan-at-step", type=int, default=-1, help=argparse.SUPPRESS)
    return p


def given_flags(argv: List[str]) -> dict:
    """The flags written on the command line ``argv`` (dest -> parsed value), defaults left out."""
    p = parser()
    for action in p._actions:  # argparse has no public way to drop every default
        action.default = argparse.SUPPRESS
    return vars(p.parse_args(argv))


def check_options(args) -> None:
    """Refuse non-positive counts among the flags that are not Config fields."""
    if args.num_seeds <= 0:
        raise ConfigError(f"--num-seeds must be positive, got {args.num_seeds}")
    for name in ("eval_every", "eval_episodes", "chunk_steps"):
        v = getattr(args, name)
        if v is not None and v <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {v}")
    if args.checkpoint_every is not None and args.checkpoint_every < 0:
        raise ConfigError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if args.keep < 1:
        raise ConfigError(f"--keep must be >= 1, got {args.keep}")
    if getattr(args, "host_workers", None) is not None and args.host_workers < 0:
        raise ConfigError(f"--host-workers must be >= 0, got {args.host_workers}")


def config_from_args(args) -> Config:
    """Build and validate the static Config from parsed flags."""
    from foda_jax.envs import registry

    names = registry.valid_names()
    if args.env not in names:
        raise ConfigError(f"unknown env {args.env!r}; valid names: {', '.join(names)}")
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
    chunk = args.chunk_steps if args.chunk_steps is not None else max(
        args.num_envs, min(steps, 1_000 if builtin else 10_000))
    episodes = args.eval_episodes if args.eval_episodes is not None else (5 if builtin else 10)
    cfg = Config(env=args.env, method=methods[0], total_steps=steps, num_envs=args.num_envs,
                 updates_per_step=args.updates_per_step, gamma=args.gamma, tau=args.tau,
                 foda_norm=args.foda_norm, learners=learners, chunk_steps=chunk,
                 eval_episodes=episodes, brax_backend=args.backend,
                 flat_adam=flat_adam_default(args.flat_adam),
                 update_unroll=args.update_unroll, sample_ahead=args.sample_ahead,
                 matmul_dtype=args.matmul_dtype, debug_nan_at_step=args.debug_nan_at_step, **preset)
    return check_limits(cfg)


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
    """The methods of ``--method`` (a comma list), in order."""
    return args.method.split(",")


def main(argv: Optional[List[str]] = None) -> int:
    """Parse flags, run (or resume), print; one-line errors: exit 2 bad input, 3 non-finite."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    from foda_jax import driver

    try:
        check_options(args)
        compile_cache.enable(args.compile_cache)
        if args.resume is not None:
            return _resume(args, argv)
        if args.resume_step is not None:
            raise ConfigError("--resume-step needs --resume RUN_DIR")
        return _fresh(args, argv)
    except driver.NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_NONFINITE
    except (ConfigError, ValueError, FileNotFoundError, ImportError) as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _one_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def _fresh(args, argv: List[str]) -> int:
    """A new run: validate everything, then write run_info.json, train, checkpoint."""
    from foda_jax import driver, envs, runinfo
    from foda_jax.agent import env_kwargs

    cfg = config_from_args(args)
    labels, hypers, seeds = grid(args, cfg)
    host = sharding.host_slice(len(labels))  # several hosts: this one's runs (docs/scaling.md)
    devs = sharding.resolve_devices(args.devices, len(host))
    run_dir = sharding.host_run_dir(args.run_dir or os.path.join(
        "runs", f"{args.env}-{args.method.replace(',', '+')}-{time.strftime('%Y%m%d-%H%M%S')}"), host)
    _refuse_existing(run_dir)
    driver.check_memory(cfg, len(host) // len(devs), envs.make(cfg.env, **env_kwargs(cfg)))
    keys = jax.vmap(jax.random.PRNGKey)(jax.numpy.asarray(seeds))
    spec = sharding.host_spec(driver.RunSpec(cfg, labels, driver.stack_hypers(hypers), keys), host)
    labels = spec.labels
    options = {"eval_every": args.eval_every or max(cfg.chunk_steps, cfg.total_steps // 20),
               "checkpoint_every": (args.checkpoint_every if args.checkpoint_every is not None
                                    else CHECKPOINT_CHUNKS * cfg.chunk_steps),
               "keep": args.keep}
    print(f"{cfg.env}: {len(labels)} run(s) [{args.method}] x {cfg.total_steps} env steps, "
          f"hidden {cfg.hidden}, batch {cfg.batch_size}, {len(devs)} {devs[0].platform} device(s); "
          f"logs in {run_dir}")
    from foda_jax import checkpoint  # imports orbax: only once the input is known to be good

    os.makedirs(run_dir, exist_ok=True)
    runinfo.write(run_dir, cfg, labels, argv=[sys.argv[0]] + argv, options=options)
    ckpt = checkpoint.Manager(run_dir, spec, options["checkpoint_every"], options["keep"],
                              meta={"options": options, "argv": argv})
    return _train(spec, run_dir, options, args, ckpt)


def _refuse_existing(run_dir: str) -> None:
    """A fresh run never writes into a directory that already holds a run."""
    for name in ("checkpoints", "metrics.csv"):
        if os.path.exists(os.path.join(run_dir, name)):
            raise ConfigError(f"{run_dir} already holds a run ({name}); continue it with "
                              f"--resume {run_dir} or choose another --run-dir")


def _train(spec, run_dir: str, options: dict, args, ckpt, state=None) -> int:
    from foda_jax import driver
    from foda_jax.envs import sim_names

    # MetaWorld steps on the host CPU: same learning step, host-side env loop
    loop = functools.partial(driver.run, devices=args.devices)
    if spec.cfg.env in sim_names.METAWORLD:
        from foda_jax import host_loop
        loop = functools.partial(host_loop.run, workers=args.host_workers, devices=args.devices)
    try:
        out = loop(spec, run_dir, eval_every=options["eval_every"], progress=not args.no_progress,
                   ckpt=ckpt, state=state)
    finally:
        ckpt.close()
    steady = out.get("steady_env_steps_per_s")
    after = f" ({steady:,.0f} steady, compiles left out)" if steady else ""
    print(f"done in {out['wall_s']:.1f}s, {out['env_steps_per_s']:,.0f} env-steps/s{after}; "
          f"final eval returns {['%.1f' % x for x in out['final_eval'] or []]}")
    return EXIT_OK


def _resume(args, argv: List[str]) -> int:
    """Continue RUN_DIR from a verified checkpoint; refuses (exit 2) before touching anything."""
    from foda_jax import checkpoint, runinfo

    given = given_flags(argv)
    if "run_dir" in given and os.path.abspath(args.run_dir) != os.path.abspath(args.resume):
        raise ConfigError("--run-dir cannot be given with --resume (the run continues in RUN_DIR)")
    args.resume = sharding.host_run_dir(args.resume)  # this host's part of a multi-host run
    meta = checkpoint.peek(args.resume, step=args.resume_step)  # flags are checked before the state is read
    step, saved = meta["env_steps"], checkpoint.config_from_dict(meta["config"])
    cfg, options = resumed_config(meta, saved, given), resumed_options(meta, given)
    if step > cfg.total_steps:
        raise ConfigError(f"--steps {cfg.total_steps} is below the checkpoint's env step {step}")
    if cfg.chunk_steps != saved.chunk_steps and step % cfg.chunk_steps:
        raise ConfigError(f"--chunk-steps {cfg.chunk_steps} does not divide the checkpoint's env step {step}")
    r = checkpoint.load(args.resume, step=step)  # verifies the state
    if step == cfg.total_steps:
        print(f"{args.resume}: complete at env step {step} of {cfg.total_steps}; nothing to do "
              f"(pass --steps to extend it)")
        return EXIT_OK
    checkpoint.check_metrics(args.resume, meta)
    # --- every check passed: from here on the run directory is modified ---
    moved = checkpoint.discard_after(args.resume, r.step)
    dropped = checkpoint.truncate_metrics(args.resume, r.meta)
    runinfo.record_resume(args.resume, r.step, argv=[sys.argv[0]] + argv, options=options,
                          discarded_checkpoints=moved)
    spec = dataclasses.replace(r.spec, cfg=cfg)
    print(f"{args.resume}: resuming {spec.num_runs} run(s) at env step {r.step} of {cfg.total_steps} "
          f"(dropped {dropped} metrics rows logged after the checkpoint"
          + (f"; moved checkpoints {moved} to {checkpoint.DISCARDED}/" if moved else "") + ")")
    meta = {"options": options, **({"argv": r.meta["argv"]} if "argv" in r.meta else {})}
    ckpt = checkpoint.Manager(args.resume, spec, options["checkpoint_every"], options["keep"], meta=meta)
    return _train(spec, args.resume, options, args, ckpt, state=r.state)


def resumed_config(meta: dict, saved: Config, given: dict) -> Config:
    """The Config of a resumed run: ``saved`` with the resumable fields given on the command line.

    Any other flag given is checked by re-parsing the saved command line with
    and without it: if it changes a Config field that may not change (shapes,
    method, learners, env, optimiser, ...) or the set of runs, it is refused
    with a message naming the field; if it changes nothing it is accepted.
    """
    others = sorted(k for k in given if k not in RESUME_OPTIONS and k not in RESUMABLE_FLAGS)
    if others and "argv" not in meta:
        raise ConfigError(f"--resume: this checkpoint was not made by the CLI, so "
                          f"--{others[0].replace('_', '-')} cannot be checked against it; give only "
                          f"--steps, --chunk-steps, --eval-episodes, --update-unroll, --sample-ahead and "
                          f"the eval/checkpoint options")
    if others:
        base = parser().parse_args(list(meta["argv"]))
        if base.flat_adam is None:  # the saved run's backend decided it, not this one's
            base.flat_adam = saved.flat_adam
        new = argparse.Namespace(**{**vars(base), **given})
        cfg_base, cfg_new = config_from_args(base), config_from_args(new)
        bad = changed_fields(cfg_base, cfg_new, RESUMABLE_FIELDS)
        if bad:
            f = bad[0]
            raise ConfigError(f"--resume: cannot change {f} (saved {getattr(saved, f)!r}, given "
                              f"{getattr(cfg_new, f)!r}); a resumed run keeps its config (docs/runs.md)")
        if grid(base, cfg_base)[0] != grid(new, cfg_new)[0]:
            raise ConfigError("--resume: cannot change the set of runs (--method, --num-seeds, --seed, "
                              "--eta0, --lfiw-temp); a resumed run keeps its runs")
    updates = {field: given[flag] for flag, field in RESUMABLE_FLAGS.items() if flag in given}
    return check_limits(dataclasses.replace(saved, **updates))


def resumed_options(meta: dict, given: dict) -> dict:
    """eval_every, checkpoint_every and keep of a resumed run: given, else the saved ones."""
    saved = dict(meta.get("options") or {})
    cfg = meta["config"]
    defaults = {"eval_every": max(cfg["chunk_steps"], cfg["total_steps"] // 20),
                "checkpoint_every": CHECKPOINT_CHUNKS * cfg["chunk_steps"], "keep": 3}
    return {k: given[k] if k in given else saved.get(k, defaults[k]) for k in defaults}
