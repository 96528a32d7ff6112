"""``foda-train``'s runs from flags: plan and start a fresh run, resume or restart one.

:func:`fresh` validates everything (Config, run options, the grid of runs,
devices, the run directory, the memory check) before it writes, then locks
the run directory, writes ``run_info.json`` and trains. :func:`resume`
continues a run directory from a verified checkpoint with the Config, Layout
and RunOptions its flags may change by each field's metadata
(:func:`resumed_config`, :func:`resumed_layout`, :func:`resumed_options`),
restarts one killed before its first checkpoint, and finishes a complete
one. The run directory's own steps (lock, checks, checkpoints, the loops)
are :mod:`foda_jax.runner.rundir.lifecycle`'s, which a comparison's tasks share. Every
function takes the parsed flags ``args`` and the command line ``argv``;
``parse`` (the CLI parser's ``parse_args``) re-reads a saved command line.
Bad input raises a one-line ConfigError before anything is written.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Callable, List, Optional

from foda_jax import flags
from foda_jax import layout as layouts
from foda_jax.config import Config, ConfigError, changed_fields, check_limits
from foda_jax.layout import Layout
from foda_jax.runner import preempt, sharding
from foda_jax.runner.rundir import repair, lifecycle as rundir, taskdir
from foda_jax.runner import options as run_options
from foda_jax.runner.options import RunOptions
from foda_jax.runner.spec import RunSpec

Parse = Callable[[List[str]], argparse.Namespace]


@dataclasses.dataclass(frozen=True)
class Plan:
    """A fresh run, validated, before anything is written: its Config, method names, this host's
    runs, devices, run directory, built agent and run options."""

    cfg: Config
    methods: list
    run_spec: RunSpec
    devices: list
    run_dir: str
    agent: object
    options: RunOptions


def config_from_args(args) -> Config:
    """The validated Config of the parsed flags (:func:`foda_jax.flags.config_from_args`)."""
    return flags.config_from_args(args, args.env, flags.methods_of(args))


def fresh(args, argv: List[str]) -> int:
    """A new run: validate everything, lock the run directory, write run_info.json, train."""
    plan = plan_fresh(args)
    held = rundir.take_lock(rundir.make(plan.run_dir))
    with held:
        rundir.refuse_existing(plan.run_dir)  # again, under the lock: another writer may have started
        return start(plan, args, argv, held)


def plan_fresh(args, like: Optional[Layout] = None, existing_ok: bool = False) -> Plan:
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
    rundir.check(run_dir)
    if not existing_ok:
        rundir.refuse_existing(run_dir)
    agent = rundir.checked_agent(cfg, flags.layout_from_args(args, like), every_run.labels[host.start:host.stop],
                                 devs)
    return Plan(cfg, methods, sharding.host_spec(every_run, host), devs, run_dir, agent, options)


def start(plan: Plan, args, argv: List[str], held, **info_extra) -> int:
    """Write run_info.json into the locked, empty run directory of ``plan`` and train from env step 0."""
    from foda_jax.runner.rundir import runinfo  # imports orbax: only once the input is known to be good

    cfg, run_spec, devs = plan.cfg, plan.run_spec, plan.devices
    print(f"{cfg.env}: {run_spec.num_runs} run(s) [{','.join(plan.methods)}] x {cfg.total_steps} env steps, "
          f"hidden {cfg.hidden}, batch {cfg.batch_size}, {len(devs)} {devs[0].platform} device(s); "
          f"logs in {plan.run_dir}")
    runinfo.write(plan.run_dir, cfg, run_spec.labels, argv=[sys.argv[0]] + argv,
                  options=run_options.to_dict(plan.options), layout=layouts.to_dict(plan.agent.layout), **info_extra)
    ckpt = rundir.open_checkpoints(plan.run_dir, run_spec, plan.options, plan.agent.layout, argv=argv)
    return train(run_spec, plan.agent, plan.run_dir, plan.options, args, ckpt, held)


def train(run_spec, agent, run_dir: str, options: RunOptions, args, ckpt, held, state=None) -> int:
    """Train with the flags' tracker and callback (:func:`foda_jax.runner.rundir.train`); print the
    result; 0. SIGTERM / SIGINT while it runs stop it at the next chunk boundary with a checkpoint
    (:mod:`foda_jax.runner.preempt`); a second one exits at once, releasing ``held`` (the lock).
    In a comparison's task folder the per-run CSVs are written again after it."""
    from foda_jax.runner.report import tracking
    from foda_jax.runner.rundir import runinfo

    try:
        tracker = tracking.open_tracker(args.track, run_dir, run_spec.labels, runinfo.config_dict(run_spec.cfg),
                                        args.wandb_project, args.wandb_entity)
        tracker = tracking.with_callback(tracker, getattr(args, "callback", None), run_spec.labels)
        warning = flags.warmup_warning(run_spec.cfg)
        if warning:
            print(warning, file=sys.stderr)
        with preempt.StopOnSignal(on_second=held.release, save_after_s=args.save_on_stop_after) as stop:
            out = rundir.train(run_spec, agent, run_dir, options, ckpt, tracker=tracker, stop=stop, state=state)
    finally:
        ckpt.close()
        if taskdir.is_task_dir(run_dir):  # a comparison's task folder: its per-run CSVs follow
            taskdir.export_runs(run_dir, run_spec.cfg.env)
    steady = out.get("steady_env_steps_per_s")
    after = f" ({steady:,.0f} steady, compiles left out)" if steady else ""
    print(f"done in {out['wall_s']:.1f}s, {out['env_steps_per_s']:,.0f} env-steps/s{after}; "
          f"final eval returns {['%.1f' % x for x in out['final_eval'] or []]}")
    return 0


def resume(args, argv: List[str], given: dict, parse: Parse) -> int:
    """Continue RUN_DIR (``args.resume``) from a verified checkpoint, under its lock; refuses
    (exit 2) before writing. ``given``: the flags written on the command line.

    A directory killed before its first checkpoint starts again from env step 0.
    """
    from foda_jax.runner.rundir import checkpoint

    if "run_dir" in given and os.path.abspath(args.run_dir) != os.path.abspath(args.resume):
        raise ConfigError("--run-dir cannot be given with --resume (the run continues in RUN_DIR)")
    top, args.resume = args.resume, sharding.host_run_dir(args.resume)  # this host's part of a multi-host run
    if not rundir.restartable(args.resume):
        checkpoint.open_run(args.resume).close()  # a missing or non-run directory: refused before the lock
    with rundir.take_lock(args.resume) as held:
        if rundir.restartable(args.resume):
            return _restart(args, given, held, top, parse)
        return _continue(args, argv, given, held, parse)


def _continue(args, argv: List[str], given: dict, held, parse: Parse) -> int:
    """Resume from the chosen checkpoint: every check first, then repair, cut metrics.csv, train."""
    from foda_jax.runner.rundir import checkpoint, runinfo

    meta = checkpoint.peek(args.resume, step=args.resume_step)  # flags are checked before the state is read
    step, saved = meta["env_steps"], checkpoint.config_from_dict(meta["config"])
    cfg, options = resumed_config(meta, saved, given, parse), resumed_options(meta, given, args, saved)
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
        print(rundir.complete(args.resume, meta, cfg.total_steps))
        return 0
    moved, dropped = rundir.cut_back(args.resume, restored)
    old_summary = repair.set_summary_aside(args.resume)  # the run's end is redone or moved
    runinfo.record_resume(args.resume, restored.step, argv=[sys.argv[0]] + argv, options=run_options.to_dict(options),
                          layout=layouts.to_dict(layout), discarded_checkpoints=moved)
    run_spec = dataclasses.replace(restored.run_spec, cfg=cfg)
    print(f"{args.resume}: resuming {run_spec.num_runs} run(s) at env step {restored.step} of {cfg.total_steps} "
          f"(dropped {dropped} metrics rows logged after the checkpoint"
          + (f"; moved checkpoints {moved} to {checkpoint.DISCARDED}/" if moved else "")
          + (f"; moved the old summary.json to {old_summary}" if old_summary else "") + ")")
    ckpt = rundir.open_checkpoints(args.resume, run_spec, options, layout, argv=restored.meta.get("argv"))
    agent = restored.agent._replace(cfg=cfg, layout=layout)  # only resumable fields differ
    return train(run_spec, agent, args.resume, options, args, ckpt, held, state=restored.state)


def _restart(args, given: dict, held, top: str, parse: Parse) -> int:
    """A run killed before its first checkpoint: start its saved command line again from env step 0.

    Its files (metrics.csv, run_info.json, ...) are moved to ``discarded/<time>/``
    first; the new run is what the first one would have computed. ``top``:
    the --resume directory as given (``args.resume`` is this host's part).
    """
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
    base = parse(saved_argv)
    for k, v in given.items():
        setattr(base, k, v)
    base.run_dir, base.resume = top, None
    flags.check_args(base)
    saved = layouts.from_meta(info)  # the layout fields its backend decided stay as they were
    plan = plan_fresh(base, like=saved, existing_ok=True)
    moved = repair.set_aside(args.resume)
    print(f"{args.resume}: no checkpoint yet; restarting from env step 0 (its files moved to {moved}/)")
    return start(plan, base, saved_argv, held, restarted_from=moved)


def resumed_config(meta: dict, saved: Config, given: dict, parse: Parse) -> Config:
    """The Config of a resumed run: ``saved`` with the resumable fields given on the command line.

    Any other flag given (but the layout's: :func:`resumed_layout`) is checked
    by re-parsing (``parse``) the saved command line with and without it: if it
    changes a Config field that may not change (shapes, method, learners, env,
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
        base = parse(flags.without_removed_flags(meta["argv"]))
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
