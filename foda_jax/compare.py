"""Method comparison on a suite of tasks: one compiled program per task.

``foda-compare --suite=dmc --method=sac,lfiw,remert,foda --num-seeds=5 --steps=2000000``
(``python -m foda_jax.compare``)

For every task, every method x seed runs inside ONE jitted program: the
methods are points of the traced ``Hyper`` (see ``foda_jax.config``) and the
program compiles the union of their auxiliary learners, so all runs are a
single ``jax.vmap`` (MetaWorld tasks use the host loop,
``foda_jax.runner.host_loop``, with the same vmapped learning). Outputs,
under ``--run-dir RESULTS_DIR``:

* ``<task>/metrics.csv`` (the training loop's long log) and one CSV per run,
  ``<task>/<method>_seed<k>.csv``;
* ``all_runs.csv``, learning-curve PNGs, ``final_scores.md`` and the IQM
  with stratified-bootstrap CIs (``iqm.md``, ``iqm.json``, ``iqm.png``),
  all re-drawn from the CSVs by ``foda-plot RESULTS_DIR``.

Long runs checkpoint every ``--checkpoint-every`` env steps; ``--max-minutes``
stops cleanly at a chunk boundary after saving (exit code 75), and rerunning
the same command with ``--resume`` continues where it stopped (finished
tasks are skipped). SIGTERM / SIGINT stop it the same way, as they stop
``foda-train`` (:mod:`foda_jax.runner.preempt`: a checkpoint at the chunk
boundary, one line, exit 143 / 130; a second signal exits at once). One
process writes a results folder at a time: its ``writer.lock``, and each
task directory's while that task trains (:mod:`foda_jax.runner.rundir.lock`); a
second writer is refused (exit 2). See docs/experiments.md and docs/runs.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import sys
import time
from typing import List, Optional, Sequence

import jax

from foda_jax import flag_types, flags
from foda_jax.agent import build
from foda_jax.config import Config, ConfigError
from foda_jax.runner import compile_cache, preempt, sharding
from foda_jax.runner.report import logs
from foda_jax.runner.rundir import atomic, failures, lock, lifecycle as rundir, runinfo, taskdir
from foda_jax.runner.report.logs import NonFiniteError
from foda_jax.runner.groups import groups_of
from foda_jax.runner.spec import method_eta0s, variant_name

EXIT_PAUSED = 75  # stopped by --max-minutes after saving; rerun with --resume


@dataclasses.dataclass(frozen=True)
class Suite:
    """Default tasks, methods and env steps of a suite (sizes: ``--preset``'s rule)."""

    tasks: tuple
    methods: tuple
    steps: int


SUITES = {
    "dmc": Suite(("walker-run", "fish-swim", "hopper-hop", "hopper-stand", "cheetah-run",
                  "humanoid-stand"), ("foda", "lfiw", "sac", "remert"), 2_000_000),
    "mujoco": Suite(("humanoid", "ant", "halfcheetah", "hopper", "walker2d"),
                    ("foda", "lfiw", "sac", "remert"), 2_000_000),
    "metaworld": Suite(("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep",
                        "hammer"), ("foda", "lfiw", "sac", "remern"), 1_500_000),
    "builtin": Suite(("pendulum",), ("foda", "lfiw", "sac", "remert"), 20_000),
}


class Paused(Exception):
    """Raised at a chunk boundary once the --max-minutes budget is spent (after saving)."""


class StoppedBetweenTasks(Exception):
    """A SIGTERM / SIGINT that came while no task was training: the finished tasks are saved."""

    def __init__(self, signum: int, before: str):
        self.exit_code = 128 + int(signum)
        super().__init__(f"stopped by {signal.Signals(signum).name} before {before}; every finished "
                         f"task is saved; continue with --resume")


def add_compare_flags(p: argparse.ArgumentParser) -> None:
    """The run flags of :mod:`foda_jax.flags` plus those only a suite of tasks has."""
    g = flags.argument_sections(p)
    g["task and method"].add_argument("--tasks", type=flags.csv_list(flags.task_name), default=None,
                                      help="comma list of tasks, each " + flags.TASK_NAME_HELP + " (default: the suite's)")
    flags.add_run_flags(p, method_default="the suite's", steps_default="the suite's",
                        run_dir_default="results/<suite>")
    ck, ev = g["checkpoints"], g["evaluation and logging"]
    ck.add_argument("--resume", nargs="?", const=True, default=False, metavar="RUN_DIR", help="continue the "
                    "runs saved in RUN_DIR (bare: in --run-dir); finished tasks are skipped")
    ck.add_argument("--max-minutes", type=float, default=None,
                    help="stop cleanly at the first chunk boundary after this many minutes (saved; exit 75)")
    ck.add_argument("--save-on-stop-after", type=flag_types.nonnegative, default=flags.SAVE_ON_STOP_AFTER_S,
                    metavar="SECONDS", help="on SIGTERM or SIGINT the task stops after its current chunk and saves a "
                    "checkpoint, unless the newest one is younger than this (docs/runs.md)")
    ev.add_argument("--bootstrap-reps", type=int, default=2000, help="stratified bootstrap replicates for the IQM CI")
    ev.add_argument("--no-plots", action="store_true", help="skip PNG/table/IQM (run foda-plot later)")


def parser() -> argparse.ArgumentParser:
    """Argument parser of ``foda-compare`` (``python -m foda_jax.compare``)."""
    p = flag_types.OneLineParser(prog=flag_types.prog_name("python -m foda_jax.compare"), description=__doc__,
                                 formatter_class=flags.HelpFormatter)
    g = flags.argument_sections(p)
    g["task and method"].add_argument("--suite", choices=sorted(SUITES), default="builtin", help="task suite")
    g["performance"].add_argument("--measure-cost", action="store_true",
                   help="only time each method alone vs the shared program (first task) and exit")
    add_compare_flags(p)
    p.set_defaults(num_seeds=5)  # a comparison is over seeds: the paper's five
    return p


def task_config(args, task: str, methods: Sequence[str]) -> Config:
    """The static Config of ``task``'s shared program (learners = union over ``methods``)."""
    return flags.config_from_args(args, task, methods, default_steps=SUITES[args.suite].steps)


def resolve(args, sweep_eta0: bool = False):
    """Fill suite defaults into ``args`` and check them; returns (tasks, methods, sweep_eta0).

    Several ``--eta0`` values make an eta0 sweep (one variant per value).
    """
    suite = SUITES[args.suite]
    tasks = list(args.tasks or suite.tasks)
    methods = flags.methods_of(args, default=suite.methods)
    from foda_jax.envs import registry

    for task in tasks:
        if registry.lookup(task) is None:
            raise ConfigError(f"--tasks: {registry.unknown_message(task)}")
    flags.check_args(args)
    if len(args.lfiw_temp) != 1:
        raise ConfigError(f"--lfiw-temp takes one value here (per-run files are named by method and eta0), "
                          f"got {args.lfiw_temp}")
    if isinstance(args.resume, str):  # --resume RUN_DIR, as foda-train spells it
        if args.run_dir and os.path.abspath(args.run_dir) != os.path.abspath(args.resume):
            raise ConfigError(f"--resume {args.resume} and --run-dir {args.run_dir} name two folders; give one")
        args.run_dir, args.resume = args.resume, True
    sweep_eta0 = sweep_eta0 or len(flags.eta0s_of(args)) > 1
    args.run_dir = args.run_dir or os.path.join("results", "sensitivity" if sweep_eta0 else args.suite)
    return tasks, methods, sweep_eta0


# --- checkpointing -------------------------------------------------------
class BudgetCheckpointer:
    """Wraps a checkpoint Manager (or None); past ``deadline`` it saves at the chunk boundary and raises Paused."""

    def __init__(self, inner, deadline: Optional[float]):
        self.inner, self.deadline = inner, deadline

    def latest_step(self):
        """The inner manager's newest checkpoint step (None: none saved, -1: unknown)."""
        return self.inner.latest_step() if hasattr(self.inner, "latest_step") else None

    def age_s(self):
        """Seconds since the inner manager's newest checkpoint (None if unknown): for a signal's stop."""
        return self.inner.age_s() if hasattr(self.inner, "age_s") else None

    def save(self, env_steps: int, state) -> None:
        """Save now through the inner manager (a signal's stop, :func:`foda_jax.runner.preempt.stop`)."""
        self.inner.save(env_steps, state)

    def maybe_save(self, env_steps: int, state, force: bool = False):
        """Delegate (True if it saved); past the deadline force a save and stop (unless final)."""
        stop = self.deadline is not None and time.time() >= self.deadline and not force
        saved = self.inner is not None and self.inner.maybe_save(env_steps, state, force=force or stop)
        if stop:
            raise Paused(env_steps)
        return saved


# --- one task ------------------------------------------------------------
def run_task(args, task: str, methods, sweep_eta0: bool, deadline: Optional[float], stop=None) -> dict:
    """Train every method x seed of ``task`` in one program, holding ``task_dir``'s lock; write its
    CSVs. Returns the loop's summary, or a finished task's summary.json with ``"skipped": True``.
    May raise Paused, or ``stop``'s (a StopOnSignal) preempt.Stopped after a signal."""
    task_dir = rundir.make(os.path.join(args.run_dir, task))
    with rundir.take_lock(task_dir) as held:
        if stop is None:
            return _run_task(args, task, task_dir, methods, sweep_eta0, deadline, stop)
        before, stop.on_second = stop.on_second, _release_all(held.release, stop.on_second)
        try:  # a second signal releases this lock too, then exits at once
            return _run_task(args, task, task_dir, methods, sweep_eta0, deadline, stop)
        finally:
            stop.on_second = before


def _release_all(*releases):
    """One callable running every one of ``releases`` (each lock's release), whatever the others do."""
    def release():
        for r in releases:
            try:
                r()
            except Exception:
                pass
    return release


def _run_task(args, task: str, task_dir: str, methods, sweep_eta0: bool, deadline: Optional[float], stop) -> dict:
    """:func:`run_task` under the task directory's lock: the task checked against its newest
    checkpoint (:func:`foda_jax.runner.rundir.taskdir.open_task`), then the run directory's shared
    steps (:mod:`foda_jax.runner.rundir.lifecycle`): restore or build, checkpoints, train."""
    from foda_jax.runner.report import tracking
    from foda_jax.runner.rundir import runinfo

    cfg = task_config(args, task, methods)
    options = flags.options_from_args(args, cfg)
    run_spec = flags.grid(args, cfg, methods, variants=True, sweep_eta0=sweep_eta0)
    start = taskdir.open_task(task_dir, cfg, run_spec.labels, options, flags.layout_from_args(args),
                              {name: getattr(args, name) for name in flags.LAYOUT_FLAGS}, args.resume)
    layout = start.layout
    if start.status == "done":
        past = start.meta["env_steps"] - cfg.total_steps
        print(f"{task}: finished earlier" + (f", at env step {start.meta['env_steps']}" if past > 0 else "") + "; skipped")
        taskdir.export_runs(task_dir, task)  # a foda-train --resume may have extended it since
        return {**atomic.read_json(os.path.join(task_dir, "summary.json")), "skipped": True}
    if start.status == "resume":
        restored = taskdir.restore_checkpoint(task_dir, start)
        state, agent = restored.state, restored.agent._replace(cfg=cfg, layout=layout)
    else:
        moved = taskdir.set_aside(task_dir)
        if moved:
            print(f"{task}: no finished checkpoint; its files are set aside in {moved}, starting at env step 0")
        devices = sharding.resolve_devices(options.devices, run_spec.num_runs)
        state, agent = None, rundir.checked_agent(cfg, layout, run_spec.labels, devices)
    ckpt = rundir.open_checkpoints(task_dir, run_spec, options, layout)
    variants = ", ".join(dict.fromkeys(lab["variant"] for lab in run_spec.labels))
    print(f"{task}: {run_spec.num_runs} runs ({variants} x {args.num_seeds} seeds) in one program, learners "
          f"{sorted(cfg.active_learners)}, {cfg.total_steps} env steps each, hidden {cfg.hidden}; "
          f"{jax.devices()[0].platform}")
    try:
        tracker = tracking.open_tracker(args.track, task_dir, run_spec.labels, runinfo.config_dict(cfg),
                                        args.wandb_project, args.wandb_entity)
        warning = flags.warmup_warning(cfg)
        if warning:
            print(f"{task}: {warning}", file=sys.stderr)
        out = rundir.train(run_spec, agent, task_dir, options, BudgetCheckpointer(ckpt, deadline), tracker=tracker,
                           stop=stop, state=state)
    except preempt.Stopped as e:
        raise preempt.Stopped(e.signum, e.env_steps, e.checkpoint, e.saved, e.age_s, where=task) from None
    finally:
        ckpt.close()
        taskdir.export_runs(task_dir, task)
    return out


# --- the suite -----------------------------------------------------------
def write_manifest(args, tasks, methods, sweep_eta0: bool) -> None:
    """RESULTS_DIR/manifest.json: what plot needs (tasks, variant order, metric), merged over calls."""
    path = os.path.join(args.run_dir, "manifest.json")
    old = {}
    if os.path.exists(path):
        old = atomic.read_json(path)
    eta0s = flags.eta0s_of(args)
    variants = [variant_name(m, e, sweep_eta0) for m in methods for e in method_eta0s(m, eta0s, args.foda_norm)]
    metaworld = any(flags.is_host_task(t) for t in tasks)
    man = {"suite": args.suite, "tasks": list(dict.fromkeys(old.get("tasks", []) + tasks)),
           "variants": list(dict.fromkeys(old.get("variants", []) + variants)),
           "metric": "eval_success" if metaworld else "eval_return",
           "seeds": args.num_seeds, "steps": args.steps or SUITES[args.suite].steps,
           "command": " ".join(["foda-sensitivity" if sweep_eta0 else "foda-compare"] + sys.argv[1:])}
    atomic.write_json(path, man)


def run_suite(args, sweep_eta0: bool = False):
    """Run every task of ``args`` (one program each), then draw the plots and tables.

    Returns (exit code, {task: the loop's summary incl. the final run-stacked "state"}).
    Exit code 0 when every task finished, EXIT_PAUSED when --max-minutes stopped it. The
    results folder's lock is held throughout (LockError if another process writes it);
    SIGTERM / SIGINT raise preempt.Stopped (a task saved at its chunk boundary) or
    :class:`StoppedBetweenTasks`.
    """
    tasks, methods, sweep_eta0 = resolve(args, sweep_eta0)
    rundir.check(args.run_dir)  # a file, or under one: one line, as foda-train says it
    with rundir.take_lock(rundir.make(args.run_dir)) as held, \
            preempt.StopOnSignal(on_second=held.release, save_after_s=args.save_on_stop_after) as stop:
        return _run_suite(args, tasks, methods, sweep_eta0, stop)


def _run_suite(args, tasks, methods, sweep_eta0: bool, stop):
    """:func:`run_suite` under the results folder's lock and ``stop`` (a StopOnSignal)."""
    runinfo.record_provenance(args.run_dir)  # versions, devices, commit of this call (before the budget's clock)
    deadline = time.time() + 60.0 * args.max_minutes if args.max_minutes else None
    write_manifest(args, tasks, methods, sweep_eta0)
    results, paused, trained = {}, None, False
    for task in tasks:
        if stop.requested:
            raise StoppedBetweenTasks(stop.signum, f"task {task}")
        if trained and deadline is not None and time.time() >= deadline:  # every call trains a chunk
            paused = f"before {task}"
            break
        try:
            results[task] = run_task(args, task, methods, sweep_eta0, deadline, stop)
            trained = trained or not results[task].get("skipped")
        except Paused as p:
            paused = f"{task} at env step {p.args[0]}"
            break
    if stop.requested:
        raise StoppedBetweenTasks(stop.signum, "the plots (foda-plot draws them)")
    if not args.no_plots:
        from foda_jax.analysis import plot

        try:
            for path in plot.redraw(args.run_dir, reps=args.bootstrap_reps):
                print(f"wrote {path}")
        except (FileNotFoundError, ValueError) as e:
            print(f"no plots yet: {e}")
    if paused:
        print(f"paused ({paused}) after {args.max_minutes} min; state saved. Rerun the same "
              "command with --resume to continue.")
        return EXIT_PAUSED, results
    print(f"all {len(tasks)} task(s) done; results in {args.run_dir}")
    return 0, results


def main(argv: Optional[List[str]] = None, sweep_eta0: bool = False, prog_parser=None) -> int:
    """Entry point: parse flags, run the suite; one-line errors (exit 2 bad input or a results
    folder another process writes, 3 non-finite, 4 could not write, 5 out of memory, 130 / 143
    stopped by SIGINT / SIGTERM)."""
    args = (prog_parser or parser()).parse_args(argv)
    try:
        compile_cache.enable(args.compile_cache)
        if getattr(args, "measure_cost", False):
            return measure_cost(args)
        return run_suite(args, sweep_eta0)[0]
    except (preempt.Stopped, StoppedBetweenTasks, failures.MachineError) as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except (ConfigError, ValueError, FileNotFoundError, lock.LockError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:
        machine = failures.classify(e, "comparing")  # a failed write or allocation: exit 4 / 5, one line
        if machine is None:
            raise
        print(f"error: {machine}", file=sys.stderr)
        return machine.exit_code


# --- the shared program's cost -------------------------------------------
class TimedProgram:
    """The compiled chunk of ``methods`` x seeds on ``task``, past warm-up, ready to time."""

    def __init__(self, args, task: str, methods):
        from foda_jax.runner.programs import Programs

        cfg = dataclasses.replace(task_config(args, task, methods), warmup_steps=0)
        run_spec = flags.grid(args, cfg, methods, variants=True)
        self.name, self.runs, self.learners = "+".join(methods), run_spec.num_runs, sorted(cfg.active_learners)
        options = flags.options_from_args(args, cfg)
        chunk_iters = logs.chunk_iters(cfg, options.chunk_steps)
        self.updates = chunk_iters * cfg.updates_per_iter  # per run and chunk
        agent = build(cfg, layout=flags.layout_from_args(args))
        groups = groups_of(agent.layout, run_spec.labels)
        self.grouped = groups is not None
        progs = Programs(agent, chunk_iters, options.eval_episodes, groups=groups)
        self.chunk = progs.chunk
        self.state, m = self.chunk(progs.init(run_spec.keys, run_spec.hypers))  # compiles
        jax.block_until_ready(m)
        self.best = float("inf")

    def time_chunk(self) -> None:
        """Run one chunk; keep the fastest wall time seen."""
        t0 = time.perf_counter()
        self.state, m = self.chunk(self.state)
        jax.block_until_ready(m)
        self.best = min(self.best, time.perf_counter() - t0)

    def per_run_rate(self) -> float:
        """Gradient updates per second of one run (all runs progress in parallel)."""
        return self.updates / self.best


def measure_cost(args, rounds: int = 3) -> int:
    """Print a Markdown table: each method alone vs the shared program, per-run update rates.

    Programs are compiled first, then timed round-robin (``rounds`` chunks
    each, fastest kept), so a load change on the machine hits all alike.
    """
    tasks, methods, _ = resolve(args)
    if flags.is_host_task(tasks[0]):
        raise ConfigError("--measure-cost needs a jittable task (the host loop is env-bound)")
    progs = [TimedProgram(args, tasks[0], [m]) for m in methods]
    progs.append(TimedProgram(args, tasks[0], methods))
    for _ in range(rounds):
        for p in progs:
            p.time_chunk()
    shared = progs[-1]
    cfg = task_config(args, tasks[0], methods)
    print(f"{tasks[0]}, hidden {cfg.hidden}, batch {cfg.batch_size}, {args.num_seeds} seed(s) per method, "
          f"{jax.devices()[0].platform}, best of {rounds} chunks of {progs[0].updates} updates:")
    print("| program | runs | learners | updates/s per run | run-updates/s (all runs) | "
          "compute per run-update in the shared program |")
    print("|---|---|---|---|---|---|")
    for p in progs:
        r = p.per_run_rate()
        print(f"| {p.name}{' (grouped)' if p.grouped else ''} | {p.runs} | {','.join(p.learners) or '-'} | {r:.3g} | {r * p.runs:.3g} | "
              f"{r * p.runs / (shared.per_run_rate() * shared.runs):.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
