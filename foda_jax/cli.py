"""Command line: flags -> Config + RunSpec -> the training loop. Bad input exits 2.

``python -m foda_jax.train --env=pendulum --method=foda --num-seeds=2``.
Comma lists in ``--method``, ``--eta0`` and ``--lfiw-temp`` build a grid of
runs (x seeds) that all share ONE compiled program (a vmap over Hyper).
``--resume RUN_DIR`` continues a run from its newest checkpoint
(docs/runs.md). One process writes a run directory at a time (its
``writer.lock``). SIGTERM and SIGINT stop the run at the end of its chunk
with a checkpoint; a second signal exits at once.

Exit codes (docs/runs.md): 0 done, 2 bad input (flags, run directory,
checkpoint; nothing was written), 3 stopped on a non-finite loss (every run
diverged, or one with ``--stop-on-diverge``), 4 could
not write (disk full, file-size limit), 5 out of memory, 130 stopped by
SIGINT, 143 stopped by SIGTERM.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import List, Optional

from foda_jax import flag_types, flags
from foda_jax import layout as layouts
from foda_jax.agent import build
from foda_jax.config import Config, ConfigError, changed_fields, check_limits
from foda_jax.layout import Layout
from foda_jax.runner import compile_cache, failures, lock, preempt, repair, sharding
from foda_jax.runner import options as run_options
from foda_jax.runner.options import RunOptions
from foda_jax.runner.logs import NonFiniteError
from foda_jax.runner.groups import groups_of
from foda_jax.runner.memory import check_memory

EXIT_OK, EXIT_BAD_INPUT, EXIT_NONFINITE, EXIT_INTERRUPTED = 0, 2, 3, 130
EXIT_WRITE, EXIT_MEMORY = failures.EXIT_WRITE, failures.EXIT_MEMORY  # 4, 5; 143: SIGTERM


def parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (``--help`` documents every flag)."""
    p = flag_types.OneLineParser(prog=flag_types.prog_name("python -m foda_jax.train"), description=__doc__,
                                 formatter_class=flags.HelpFormatter)
    g = flags.argument_sections(p)
    g["task and method"].add_argument("--env", default="pendulum", type=flags.task_name,
                                      help="task name: " + flags.TASK_NAME_HELP)
    flags.add_run_flags(p, method_default="foda", steps_default="20000 on builtin tasks, 1M otherwise",
                        run_dir_default="runs/<env>-<method>-<time>")
    g["checkpoints"].add_argument("--resume", default=None, metavar="RUN_DIR",
                                  help="continue the run saved in RUN_DIR (docs/runs.md)")
    g["checkpoints"].add_argument("--resume-step", type=flag_types.integer, default=None, metavar="ENV_STEP",
                   help="with --resume: continue from this checkpoint instead of the newest "
                        "(newer ones are moved to RUN_DIR/discarded/)")
    g["checkpoints"].add_argument("--save-on-stop-after", type=flag_types.nonnegative, default=flags.SAVE_ON_STOP_AFTER_S,
                   metavar="SECONDS", help="on SIGTERM or SIGINT the run stops after its current chunk and "
                   "saves a checkpoint, unless the newest one is younger than this (docs/runs.md)")
    return p


def given_flags(argv: List[str]) -> dict:
    """The flags written on the command line ``argv`` (dest -> parsed value), defaults left out."""
    p = parser()
    for action in p._actions:  # argparse has no public way to drop every default
        action.default = argparse.SUPPRESS
    return vars(p.parse_args(argv))


def config_from_args(args) -> Config:
    """The validated Config of the parsed flags (:func:`foda_jax.flags.config_from_args`)."""
    return flags.config_from_args(args, args.env, flags.methods_of(args))


def main(argv: Optional[List[str]] = None, callback=None) -> int:
    """Parse flags, run (or resume), print; one-line errors with the exit codes of the module doc.
    ``callback(env_steps, {run name: {metric: value}})``, if given, gets the metrics the logs
    write (:class:`foda_jax.runner.tracking.CallbackSink`; ``foda_jax.fit`` uses it)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    args.callback = callback
    try:
        flags.check_args(args)
        compile_cache.enable(args.compile_cache)
        if args.resume is not None:
            return _resume(args, argv)
        if args.resume_step is not None:
            raise ConfigError("--resume-step needs --resume RUN_DIR")
        return _fresh(args, argv)
    except NonFiniteError as e:
        return _fail(e, EXIT_NONFINITE)
    except preempt.Stopped as e:
        return _fail(e, e.exit_code)
    except (ConfigError, lock.LockError) as e:
        return _fail(e, EXIT_BAD_INPUT)
    except failures.MachineError as e:
        return _fail(e, e.exit_code)
    except KeyboardInterrupt:  # before the run directory is locked (then SIGINT stops the run)
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as e:
        run_dir = args.resume or args.run_dir
        machine = failures.classify(e, "training", run_dir and os.path.join(run_dir, "checkpoints"))
        if machine is not None:
            return _fail(machine, machine.exit_code)
        if isinstance(e, (ValueError, FileNotFoundError, ImportError)):
            return _fail(e, EXIT_BAD_INPUT)
        raise


def _fail(e: BaseException, code: int) -> int:
    """Print ``error: <first line of e>`` on stderr; return ``code``."""
    print(f"error: {_one_line(e)}", file=sys.stderr)
    return code


def _one_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


def _fresh(args, argv: List[str]) -> int:
    """A new run: validate everything, lock the run directory, write run_info.json, train."""
    plan = _plan_fresh(args)
    held = _lock(_make_run_dir(plan["run_dir"]))
    with held:
        _refuse_existing(plan["run_dir"])  # again, under the lock: another writer may have started
        return _start(plan, args, argv, held)


def _plan_fresh(args, like: Optional[Layout] = None, existing_ok: bool = False) -> dict:
    """Everything a fresh run needs, validated; nothing is written (ConfigError, one line).

    ``like``: the layout fields left unset take its values (:func:`foda_jax.flags.layout_from_args`);
    ``existing_ok``: the run directory may hold a run (a restart, which sets its files aside first).
    """
    cfg = config_from_args(args)
    options = flags.options_from_args(args, cfg)
    methods = flags.methods_of(args)
    every_run = flags.grid(args, cfg, methods)
    host = sharding.host_slice(every_run.num_runs)  # several hosts: this one's runs (docs/scaling.md)
    devs = sharding.resolve_devices(options.devices, len(host))
    run_dir = sharding.host_run_dir(args.run_dir or os.path.join(
        "runs", f"{args.env}-{'+'.join(methods)}-{time.strftime('%Y%m%d-%H%M%S')}"), host)
    _check_run_dir(run_dir)
    if not existing_ok:
        _refuse_existing(run_dir)
    agent = build(cfg, layout=flags.layout_from_args(args, like))  # builds the env: once per run
    grouped = len(devs) == 1 and groups_of(agent.layout, every_run.labels[host.start:host.stop]) is not None
    check_memory(cfg, len(host) // len(devs), agent.spec, grouped=grouped)
    return {"cfg": cfg, "methods": methods, "run_spec": sharding.host_spec(every_run, host), "devices": devs,
            "run_dir": run_dir, "agent": agent, "options": options}


def _start(plan: dict, args, argv: List[str], held, **info_extra) -> int:
    """Write run_info.json into the locked, empty run directory of ``plan`` and train from env step 0."""
    from foda_jax.runner import checkpoint, runinfo  # imports orbax: only once the input is known to be good

    cfg, run_spec, devs, run_dir, options = (plan[k] for k in ("cfg", "run_spec", "devices", "run_dir", "options"))
    print(f"{cfg.env}: {run_spec.num_runs} run(s) [{','.join(plan['methods'])}] x {cfg.total_steps} env steps, "
          f"hidden {cfg.hidden}, batch {cfg.batch_size}, {len(devs)} {devs[0].platform} device(s); "
          f"logs in {run_dir}")
    layout, saved_options = layouts.to_dict(plan["agent"].layout), run_options.to_dict(options)
    runinfo.write(run_dir, cfg, run_spec.labels, argv=[sys.argv[0]] + argv, options=saved_options, layout=layout,
                  **info_extra)
    ckpt = checkpoint.Manager(run_dir, run_spec, options.checkpoint_every, options.keep,
                              meta={"options": saved_options, "layout": layout, "argv": argv})
    return _train(run_spec, plan["agent"], run_dir, options, args, ckpt, held)


def _check_run_dir(run_dir: str) -> None:
    """Refuse a --run-dir that is a file, lies under a file, or cannot be created or written."""
    path = os.path.abspath(run_dir)
    if os.path.exists(path) and not os.path.isdir(path):
        raise ConfigError(f"--run-dir {run_dir} is a file, not a directory")
    parent = path
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise ConfigError(f"--run-dir {run_dir} lies under {parent}, which is a file")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--run-dir {run_dir}: cannot write {parent} (permission denied)")


def _make_run_dir(run_dir: str) -> str:
    """Create ``run_dir`` (and parents); a one-line ConfigError if the file system refuses."""
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--run-dir {run_dir}: cannot create it ({e.strerror})") from None
    return run_dir


def _lock(run_dir: str) -> lock.RunLock:
    """Take the run directory's writer lock (LockError, one line, if another process holds it)."""
    try:
        return lock.acquire(run_dir, note=print)
    except PermissionError as e:
        raise ConfigError(f"{run_dir}: cannot write its lock file ({e.strerror})") from None


def _refuse_existing(run_dir: str) -> None:
    """A fresh run never writes into a directory that already holds a run (or is being written)."""
    lock.refuse_if_held(run_dir)
    for name in ("checkpoints", "metrics.csv"):
        if os.path.exists(os.path.join(run_dir, name)):
            raise ConfigError(f"{run_dir} already holds a run ({name}); continue it with "
                              f"--resume {run_dir} or choose another --run-dir")


def _train(run_spec, agent, run_dir: str, options: RunOptions, args, ckpt, held, state=None) -> int:
    """Run the scan loop (or, for MetaWorld, the host loop) with checkpoints; print the result.

    SIGTERM / SIGINT while it runs stop it at the next chunk boundary with a
    checkpoint (:mod:`foda_jax.runner.preempt`); a second one exits at once,
    releasing ``held`` (the run directory's lock).
    """
    from foda_jax.runner import loop, runinfo, tracking

    run = loop.run
    if flags.is_host_task(run_spec.cfg.env):  # MetaWorld steps on the host CPU: same learning step
        from foda_jax.runner import host_loop
        run = host_loop.run
    try:
        tracker = tracking.open_tracker(args.track, run_dir, run_spec.labels, runinfo.config_dict(run_spec.cfg),
                                        args.wandb_project, args.wandb_entity)
        tracker = tracking.with_callback(tracker, getattr(args, "callback", None), run_spec.labels)
        warning = flags.warmup_warning(run_spec.cfg)
        if warning:
            print(warning, file=sys.stderr)
        with preempt.StopOnSignal(on_second=held.release, save_after_s=args.save_on_stop_after) as stop:
            out = run(run_spec, run_dir, options, ckpt=ckpt, state=state, agent=agent, tracker=tracker, stop=stop)
    finally:
        ckpt.close()
    steady = out.get("steady_env_steps_per_s")
    after = f" ({steady:,.0f} steady, compiles left out)" if steady else ""
    print(f"done in {out['wall_s']:.1f}s, {out['env_steps_per_s']:,.0f} env-steps/s{after}; "
          f"final eval returns {['%.1f' % x for x in out['final_eval'] or []]}")
    return EXIT_OK


def _resume(args, argv: List[str]) -> int:
    """Continue RUN_DIR from a verified checkpoint, under its lock; refuses (exit 2) before writing.

    A directory killed before its first checkpoint starts again from env step 0.
    """
    from foda_jax.runner import checkpoint

    given = given_flags(argv)
    if "run_dir" in given and os.path.abspath(args.run_dir) != os.path.abspath(args.resume):
        raise ConfigError("--run-dir cannot be given with --resume (the run continues in RUN_DIR)")
    top, args.resume = args.resume, sharding.host_run_dir(args.resume)  # this host's part of a multi-host run
    if not _restartable(args.resume):
        checkpoint.open_run(args.resume).close()  # a missing or non-run directory: refused before the lock
    with _lock(args.resume) as held:
        if _restartable(args.resume):
            return _restart(args, argv, given, held, top)
        return _continue(args, argv, given, held)


def _restartable(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a run with no finished checkpoint (its first process was killed early)."""
    from foda_jax.runner import checkpoint

    if not os.path.isdir(run_dir) or not any(os.path.exists(os.path.join(run_dir, n))
                                             for n in (repair.RUN_INFO, repair.METRICS)):
        return False
    d = checkpoint.checkpoint_dir(run_dir)
    return not (os.path.isdir(d) and any(n.isdigit() for n in os.listdir(d)))


def _continue(args, argv: List[str], given: dict, held) -> int:
    """Resume from the chosen checkpoint: every check first, then repair, cut metrics.csv, train."""
    from foda_jax.runner import checkpoint, runinfo

    meta = checkpoint.peek(args.resume, step=args.resume_step)  # flags are checked before the state is read
    step, saved = meta["env_steps"], checkpoint.config_from_dict(meta["config"])
    cfg, options = resumed_config(meta, saved, given), resumed_options(meta, given, args, saved)
    layout = resumed_layout(meta, given)
    if step > cfg.total_steps:
        raise ConfigError(f"--steps {cfg.total_steps} is below the checkpoint's env step {step}")
    chunk = options.chunk_steps
    if chunk != run_options.saved_options(meta).get("chunk_steps") and step % chunk:
        raise ConfigError(f"--chunk-steps {chunk} does not divide the checkpoint's env step {step}")
    sharding.resolve_devices(options.devices, len(meta["labels"]))
    restored = checkpoint.load(args.resume, step=step)  # verifies the state
    checkpoint.check_metrics(args.resume, meta)
    # --- every check passed: from here on the run directory is modified ---
    problem = repair.check_run_info(args.resume)
    if problem:
        print(repair.rebuild_run_info(args.resume, meta, step, problem))
    if step == cfg.total_steps:
        return _complete(args.resume, meta, cfg)
    moved = checkpoint.discard_after(args.resume, restored.step)
    old_summary = repair.set_summary_aside(args.resume)  # the run's end is redone or moved
    dropped = checkpoint.truncate_metrics(args.resume, restored.meta)
    runinfo.record_resume(args.resume, restored.step, argv=[sys.argv[0]] + argv, options=run_options.to_dict(options),
                          layout=layouts.to_dict(layout), discarded_checkpoints=moved)
    run_spec = dataclasses.replace(restored.run_spec, cfg=cfg)
    print(f"{args.resume}: resuming {run_spec.num_runs} run(s) at env step {restored.step} of {cfg.total_steps} "
          f"(dropped {dropped} metrics rows logged after the checkpoint"
          + (f"; moved checkpoints {moved} to {checkpoint.DISCARDED}/" if moved else "")
          + (f"; moved the old summary.json to {old_summary}" if old_summary else "") + ")")
    meta = {"options": run_options.to_dict(options), "layout": layouts.to_dict(layout),
            **({"argv": restored.meta["argv"]} if "argv" in restored.meta else {})}
    ckpt = checkpoint.Manager(args.resume, run_spec, options.checkpoint_every, options.keep, meta=meta)
    agent = restored.agent._replace(cfg=cfg, layout=layout)  # only resumable fields differ
    return _train(run_spec, agent, args.resume, options, args, ckpt, held, state=restored.state)


def _complete(run_dir: str, meta: dict, cfg: Config) -> int:
    """A run whose newest checkpoint is its last step: write summary.json if a kill prevented it."""
    step = meta["env_steps"]
    if os.path.exists(os.path.join(run_dir, repair.SUMMARY)):
        print(f"{run_dir}: complete at env step {step} of {cfg.total_steps}; nothing to do "
              f"(pass --steps to extend it)")
        return EXIT_OK
    try:
        summary = repair.summary_from_metrics(run_dir, meta["labels"], step)
    except (KeyError, ValueError) as e:
        raise ConfigError(f"{run_dir}: complete, but summary.json is missing and metrics.csv cannot "
                          f"rebuild it ({_one_line(e)})") from None
    repair.write_summary(run_dir, summary)
    print(f"{run_dir}: complete at env step {step} of {cfg.total_steps}; wrote the missing summary.json "
          f"(final eval returns from metrics.csv)")
    return EXIT_OK


def _restart(args, argv: List[str], given: dict, held, top: str) -> int:
    """A run killed before its first checkpoint: start its saved command line again from env step 0.

    Its files (metrics.csv, run_info.json, ...) are moved to ``discarded/<time>/``
    first; the new run is what the first one would have computed. ``top``:
    the --resume directory as given (``args.resume`` is this host's part).
    """
    from foda_jax.runner import checkpoint

    extra = sorted(k for k in given if k not in flags.PROCESS_FLAGS)
    if extra:
        raise ConfigError(f"{args.resume} has no checkpoint yet, so --resume starts its saved command line "
                          f"again; --{extra[0].replace('_', '-')} cannot be given then")
    problem = repair.check_run_info(args.resume)
    if problem:
        raise ConfigError(f"{args.resume} has no checkpoint and its run_info.json {problem}: nothing to restart "
                          f"from; start a fresh run with another --run-dir")
    with open(os.path.join(args.resume, repair.RUN_INFO)) as f:
        info = json.load(f)
    saved_argv = flags.without_removed_flags(list(info.get("argv") or [])[1:])
    base = parser().parse_args(saved_argv)
    for k, v in given.items():
        setattr(base, k, v)
    base.run_dir, base.resume = top, None
    flags.check_args(base)
    saved = layouts.from_meta(info)  # the layout fields its backend decided stay as they were
    plan = _plan_fresh(base, like=saved, existing_ok=True)
    moved = repair.set_aside(args.resume)
    print(f"{args.resume}: no checkpoint yet; restarting from env step 0 (its files moved to {moved}/)")
    return _start(plan, base, saved_argv, held, restarted_from=moved)


def resumed_config(meta: dict, saved: Config, given: dict) -> Config:
    """The Config of a resumed run: ``saved`` with the resumable fields given on the command line.

    Any other flag given (but the layout's: :func:`resumed_layout`) is checked
    by re-parsing the saved command line with and without it: if it changes a
    Config field that may not change (shapes, method, learners, env,
    optimiser, ...) or the set of runs, it is refused with a message naming
    the field; if it changes nothing it is accepted. The run options are
    :func:`resumed_options`'.
    """
    others = sorted(k for k in given if k not in flags.RESUME_OPTIONS and k not in flags.RESUMABLE_FLAGS
                    and k not in flags.LAYOUT_FLAGS)
    if others and "argv" not in meta:
        allowed = ", ".join(f"--{f.replace('_', '-')}" for f in (*flags.RESUMABLE_FLAGS, *flags.LAYOUT_FLAGS))
        raise ConfigError(f"--resume: this checkpoint was not made by the CLI, so "
                          f"--{others[0].replace('_', '-')} cannot be checked against it; give only "
                          f"{allowed} and the run options (--chunk-steps, --eval-every, ...)")
    if others:
        base = parser().parse_args(flags.without_removed_flags(meta["argv"]))
        new = argparse.Namespace(**{**vars(base), **given})
        cfg_base, cfg_new = config_from_args(base), config_from_args(new)
        bad = changed_fields(cfg_base, cfg_new)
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


def resumed_layout(meta: dict, given: dict) -> Layout:
    """The Layout of a resumed run: the saved one (checkpoint metadata ``meta``) changed by the
    layout flags ``given`` as each field's resume rule says (:func:`foda_jax.layout.resumed`: a
    flag that would change a field whose rounding differs is refused in one line)."""
    return layouts.resumed(layouts.from_meta(meta), {k: given[k] for k in flags.LAYOUT_FLAGS if k in given})


def resumed_options(meta: dict, given: dict, args, saved: Config) -> RunOptions:
    """The RunOptions of a resumed run. A saved option (:data:`foda_jax.runner.options.SAVED`: chunk,
    evaluation and checkpoint cadence, what is kept) is the flag's value if ``given``, else the one
    checkpoint metadata ``meta`` records (an older foda_jax's ``config`` held some), else its default
    for the ``saved`` Config; a process option (devices, progress, the NaN test hook, ...) is the flag's
    value in ``args``, else its default: the hook applies to the process given it only."""
    recorded, flagged = run_options.saved_options(meta), run_options.from_flags(given)
    values = run_options.from_flags(vars(args))
    defaults = flags.option_defaults(saved, flagged.get("chunk_steps", recorded.get("chunk_steps")))
    for k in run_options.SAVED:
        values[k] = flagged[k] if k in flagged else recorded.get(k, defaults.get(k, values[k]))
    return RunOptions(**values).validate()
