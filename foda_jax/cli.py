"""Command line: flags -> Config + RunSpec -> the training loop. Bad input exits 2.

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
import os
import sys
import time
from typing import List, Optional

from foda_jax import flags
from foda_jax.agent import build
from foda_jax.config import RESUMABLE_FIELDS, Config, ConfigError, changed_fields, check_limits
from foda_jax.runner import compile_cache, sharding
from foda_jax.runner.logs import NonFiniteError
from foda_jax.runner.memory import check_memory

EXIT_OK, EXIT_BAD_INPUT, EXIT_NONFINITE, EXIT_INTERRUPTED = 0, 2, 3, 130


def parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (``--help`` documents every flag)."""
    p = argparse.ArgumentParser(prog="python -m foda_jax.train", description=__doc__,
                                formatter_class=flags.HelpFormatter)
    p.add_argument("--env", default="pendulum", help="task name (docs/environments.md)")
    flags.add_run_flags(p, method_default="foda", steps_default="20000 on builtin tasks, 1M otherwise",
                        run_dir_default="runs/<env>-<method>-<time>")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue the run saved in RUN_DIR (docs/runs.md)")
    p.add_argument("--resume-step", type=int, default=None, metavar="ENV_STEP",
                   help="with --resume: continue from this checkpoint instead of the newest "
                        "(newer ones are moved to RUN_DIR/discarded/)")
    return p


def given_flags(argv: List[str]) -> dict:
    """The flags written on the command line ``argv`` (dest -> parsed value), defaults left out."""
    p = parser()
    for action in p._actions:  # argparse has no public way to drop every default
        action.default = argparse.SUPPRESS
    return vars(p.parse_args(argv))


def config_from_args(args, like: Optional[Config] = None) -> Config:
    """The validated Config of the parsed flags (``like``: see :func:`foda_jax.flags.config_from_args`)."""
    return flags.config_from_args(args, args.env, flags.methods_of(args), like=like)


def main(argv: Optional[List[str]] = None) -> int:
    """Parse flags, run (or resume), print; one-line errors: exit 2 bad input, 3 non-finite."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    try:
        flags.check_args(args)
        compile_cache.enable(args.compile_cache)
        if args.resume is not None:
            return _resume(args, argv)
        if args.resume_step is not None:
            raise ConfigError("--resume-step needs --resume RUN_DIR")
        return _fresh(args, argv)
    except NonFiniteError as e:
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
    from foda_jax.runner import runinfo

    cfg = config_from_args(args)
    methods = flags.methods_of(args)
    every_run = flags.grid(args, cfg, methods)
    host = sharding.host_slice(every_run.num_runs)  # several hosts: this one's runs (docs/scaling.md)
    devs = sharding.resolve_devices(args.devices, len(host))
    run_dir = sharding.host_run_dir(args.run_dir or os.path.join(
        "runs", f"{args.env}-{'+'.join(methods)}-{time.strftime('%Y%m%d-%H%M%S')}"), host)
    _refuse_existing(run_dir)
    agent = build(cfg)  # builds the env: once per run
    check_memory(cfg, len(host) // len(devs), agent.spec)
    run_spec = sharding.host_spec(every_run, host)
    options = {"eval_every": flags.eval_every(args, cfg), "checkpoint_every": flags.checkpoint_every(args, cfg),
               "keep": args.keep}
    print(f"{cfg.env}: {run_spec.num_runs} run(s) [{','.join(methods)}] x {cfg.total_steps} env steps, "
          f"hidden {cfg.hidden}, batch {cfg.batch_size}, {len(devs)} {devs[0].platform} device(s); "
          f"logs in {run_dir}")
    from foda_jax.runner import checkpoint  # imports orbax: only once the input is known to be good

    os.makedirs(run_dir, exist_ok=True)
    runinfo.write(run_dir, cfg, run_spec.labels, argv=[sys.argv[0]] + argv, options=options)
    ckpt = checkpoint.Manager(run_dir, run_spec, options["checkpoint_every"], options["keep"],
                              meta={"options": options, "argv": argv})
    return _train(run_spec, agent, run_dir, options, args, ckpt)


def _refuse_existing(run_dir: str) -> None:
    """A fresh run never writes into a directory that already holds a run."""
    for name in ("checkpoints", "metrics.csv"):
        if os.path.exists(os.path.join(run_dir, name)):
            raise ConfigError(f"{run_dir} already holds a run ({name}); continue it with "
                              f"--resume {run_dir} or choose another --run-dir")


def _train(run_spec, agent, run_dir: str, options: dict, args, ckpt, state=None) -> int:
    """Run the scan loop (or, for MetaWorld, the host loop) with checkpoints; print the result."""
    from foda_jax.runner import loop

    run = functools.partial(loop.run, devices=args.devices)
    if flags.is_host_task(run_spec.cfg.env):  # MetaWorld steps on the host CPU: same learning step
        from foda_jax.runner import host_loop
        run = functools.partial(host_loop.run, workers=args.host_workers, devices=args.devices)
    try:
        out = run(run_spec, run_dir, eval_every=options["eval_every"], progress=not args.no_progress,
                  ckpt=ckpt, state=state, agent=agent)
    finally:
        ckpt.close()
    steady = out.get("steady_env_steps_per_s")
    after = f" ({steady:,.0f} steady, compiles left out)" if steady else ""
    print(f"done in {out['wall_s']:.1f}s, {out['env_steps_per_s']:,.0f} env-steps/s{after}; "
          f"final eval returns {['%.1f' % x for x in out['final_eval'] or []]}")
    return EXIT_OK


def _resume(args, argv: List[str]) -> int:
    """Continue RUN_DIR from a verified checkpoint; refuses (exit 2) before touching anything."""
    from foda_jax.runner import checkpoint, runinfo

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
    restored = checkpoint.load(args.resume, step=step)  # verifies the state
    if step == cfg.total_steps:
        print(f"{args.resume}: complete at env step {step} of {cfg.total_steps}; nothing to do "
              f"(pass --steps to extend it)")
        return EXIT_OK
    checkpoint.check_metrics(args.resume, meta)
    # --- every check passed: from here on the run directory is modified ---
    moved = checkpoint.discard_after(args.resume, restored.step)
    dropped = checkpoint.truncate_metrics(args.resume, restored.meta)
    runinfo.record_resume(args.resume, restored.step, argv=[sys.argv[0]] + argv, options=options,
                          discarded_checkpoints=moved)
    run_spec = dataclasses.replace(restored.run_spec, cfg=cfg)
    print(f"{args.resume}: resuming {run_spec.num_runs} run(s) at env step {restored.step} of {cfg.total_steps} "
          f"(dropped {dropped} metrics rows logged after the checkpoint"
          + (f"; moved checkpoints {moved} to {checkpoint.DISCARDED}/" if moved else "") + ")")
    meta = {"options": options, **({"argv": restored.meta["argv"]} if "argv" in restored.meta else {})}
    ckpt = checkpoint.Manager(args.resume, run_spec, options["checkpoint_every"], options["keep"], meta=meta)
    agent = restored.agent._replace(cfg=cfg)  # only resumable (host-side) fields differ
    return _train(run_spec, agent, args.resume, options, args, ckpt, state=restored.state)


def resumed_config(meta: dict, saved: Config, given: dict) -> Config:
    """The Config of a resumed run: ``saved`` with the resumable fields given on the command line.

    Any other flag given is checked by re-parsing the saved command line with
    and without it: if it changes a Config field that may not change (shapes,
    method, learners, env, optimiser, ...) or the set of runs, it is refused
    with a message naming the field; if it changes nothing it is accepted.
    Fields the saved run left to its backend keep the saved value.
    """
    others = sorted(k for k in given if k not in flags.RESUME_OPTIONS and k not in flags.RESUMABLE_FLAGS)
    if others and "argv" not in meta:
        allowed = ", ".join(f"--{f.replace('_', '-')}" for f in flags.RESUMABLE_FLAGS)
        raise ConfigError(f"--resume: this checkpoint was not made by the CLI, so "
                          f"--{others[0].replace('_', '-')} cannot be checked against it; give only "
                          f"{allowed} and the eval/checkpoint options")
    if others:
        base = parser().parse_args(list(meta["argv"]))
        new = argparse.Namespace(**{**vars(base), **given})
        cfg_base, cfg_new = config_from_args(base, like=saved), config_from_args(new, like=saved)
        bad = changed_fields(cfg_base, cfg_new, RESUMABLE_FIELDS)
        if bad:
            f = bad[0]
            raise ConfigError(f"--resume: cannot change {f} (saved {getattr(saved, f)!r}, given "
                              f"{getattr(cfg_new, f)!r}); a resumed run keeps its config (docs/runs.md)")
        methods_base, methods_new = flags.methods_of(base), flags.methods_of(new)
        if flags.grid(base, cfg_base, methods_base).labels != flags.grid(new, cfg_new, methods_new).labels:
            raise ConfigError("--resume: cannot change the set of runs (--method, --num-seeds, --seed, "
                              "--eta0, --lfiw-temp); a resumed run keeps its runs")
    updates = {field: given[flag] for flag, field in flags.RESUMABLE_FLAGS.items() if flag in given}
    return check_limits(dataclasses.replace(saved, **updates))


def resumed_options(meta: dict, given: dict) -> dict:
    """eval_every, checkpoint_every and keep of a resumed run: given, else the saved ones."""
    saved = dict(meta.get("options") or {})
    cfg = meta["config"]
    defaults = {"eval_every": flags.default_eval_every(cfg["chunk_steps"], cfg["total_steps"]),
                "checkpoint_every": flags.CHECKPOINT_CHUNKS * cfg["chunk_steps"], "keep": 3}
    return {k: given[k] if k in given else saved.get(k, defaults[k]) for k in defaults}
