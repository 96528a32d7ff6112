"""Method comparison on a suite of tasks: one compiled program per task.

``python -m experiments.compare --suite=dmc --methods=sac,lfiw,remert,foda --seeds=5 --steps=2000000``

For every task, every method x seed runs inside ONE jitted program: the
methods are points of the traced ``Hyper`` (see ``foda_jax.config``) and the
program compiles the union of their auxiliary learners, so all runs are a
single ``jax.vmap`` (MetaWorld tasks use the host loop, ``foda_jax.host_loop``,
with the same vmapped learning). Outputs, under ``--out RESULTS_DIR``:

* ``<task>/metrics.csv`` (the driver's long log) and one CSV per run,
  ``<task>/<method>_seed<k>.csv``;
* ``all_runs.csv``, learning-curve PNGs, ``final_scores.md`` and the IQM
  with stratified-bootstrap CIs (``iqm.md``, ``iqm.json``, ``iqm.png``),
  all re-drawn from the CSVs by ``python -m experiments.plot RESULTS_DIR``.

Long runs checkpoint every ``--checkpoint-every`` env steps; ``--max-minutes``
stops cleanly at a chunk boundary after saving (exit code 75), and rerunning
the same command with ``--resume`` continues where it stopped (finished
tasks are skipped). See docs/experiments.md.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import os
import shutil
import sys
import time
from typing import Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp

from foda_jax import cli, compile_cache
from foda_jax.config import LEARNERS, METHODS, Config, ConfigError, default_eta0, hyper_for
from foda_jax.envs import sim_names

EXIT_PAUSED = 75  # stopped by --max-minutes after saving; rerun with --resume


@dataclasses.dataclass(frozen=True)
class Suite:
    """Default tasks, methods, env steps and size preset of a suite."""

    tasks: tuple
    methods: tuple
    steps: int
    preset: str


SUITES = {
    "dmc": Suite(("walker-run", "fish-swim", "hopper-hop", "hopper-stand", "cheetah-run",
                  "humanoid-stand"), ("foda", "lfiw", "sac", "remert"), 2_000_000, "paper"),
    "mujoco": Suite(("humanoid", "ant", "halfcheetah", "hopper", "walker2d"),
                    ("foda", "lfiw", "sac", "remert"), 1_000_000, "paper"),
    "metaworld": Suite(("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep",
                        "hammer"), ("foda", "lfiw", "sac", "remern"), 1_500_000, "paper"),
    "builtin": Suite(("pendulum",), ("foda", "lfiw", "sac", "remert"), 20_000, "cpu"),
}


class Paused(Exception):
    """Raised at a chunk boundary once the --max-minutes budget is spent (after saving)."""


def csv_list(kind):
    """argparse type: a comma-separated list of ``kind`` values."""
    def parse(s: str):
        """Split ``s`` on commas and convert every item."""
        try:
            return [kind(x) for x in s.split(",") if x]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {s!r}")
    return parse


def add_size_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by compare and sensitivity: sizes, schedule, output, resume."""
    a = p.add_argument
    a("--tasks", type=csv_list(str), default=None, help="comma list of tasks (default: the suite's)")
    a("--seeds", type=int, default=5, help="seeds per method (vmapped in the task's program)")
    a("--seed", type=int, default=0, help="first seed")
    a("--steps", type=int, default=None, help="env steps per run (default: the suite's)")
    a("--out", default=None, metavar="RESULTS_DIR", help="output directory")
    a("--num-envs", type=int, default=1, help="parallel envs per run")
    a("--updates-per-step", type=float, default=1.0, help="gradient updates per env step")
    a("--preset", default=None, help="size preset of foda_jax.cli.PRESETS (default: the suite's)")
    a("--hidden", type=csv_list(int), default=None, help="hidden sizes, e.g. 256,256")
    for flag, kind in (("--batch-size", int), ("--buffer-size", int), ("--fast-size", int),
                       ("--warmup", int), ("--actor-lr", float), ("--critic-lr", float)):
        a(flag, type=kind, default=None, help="overrides the preset")
    a("--gamma", type=float, default=0.99)
    a("--tau", type=float, default=0.005)
    a("--lfiw-temp", type=float, default=5.0, help="LFIW temperature T")
    a("--foda-norm", choices=["paper", "code"], default="paper")
    a("--backend", default="mjx", help="Brax backend")
    a("--chunk-steps", type=int, default=None, help="env steps per jitted chunk")
    a("--eval-every", type=int, default=None, help="env steps between evaluations (default steps/20)")
    a("--eval-episodes", type=int, default=None)
    a("--checkpoint-every", type=int, default=None, help="env steps between checkpoints (default steps/10)")
    a("--keep", type=int, default=2, help="checkpoints kept per task")
    a("--resume", action="store_true", help="continue the runs saved in --out (finished tasks are skipped)")
    a("--max-minutes", type=float, default=None,
      help="stop cleanly at the first chunk boundary after this many minutes (saved; exit 75)")
    a("--bootstrap-reps", type=int, default=2000, help="stratified bootstrap replicates for the IQM CI")
    a("--no-progress", action="store_true")
    a("--compile-cache", default=None, metavar="DIR",
      help="XLA compilation cache ('off' to disable; default $JAX_COMPILATION_CACHE_DIR or ~/.cache/foda_jax/xla)")
    a("--no-plots", action="store_true", help="skip PNG/table/IQM (run experiments.plot later)")
    a("--host-workers", type=int, default=None, metavar="N",
      help="MetaWorld: step the runs' envs in N worker processes (default: one per run up to the CPU count; 0: none)")
    cli.add_speed_flags(p)


def parser() -> argparse.ArgumentParser:
    """Argument parser of ``python -m experiments.compare``."""
    p = argparse.ArgumentParser(prog="python -m experiments.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=sorted(SUITES), default="builtin")
    p.add_argument("--methods", type=csv_list(str), default=None,
                   help="comma list (default: the suite's); all share one program per task")
    p.add_argument("--eta0", type=float, default=None, help="FoDA eta0 (default 10; code norm 7.5)")
    p.add_argument("--measure-cost", action="store_true",
                   help="only time each method alone vs the shared program (first task) and exit")
    add_size_flags(p)
    return p


def task_config(args, task: str, methods: Sequence[str]) -> Config:
    """The static Config of ``task``'s shared program (learners = union over ``methods``)."""
    from foda_jax import cli

    builtin = task in ("pendulum", "pointmass")
    preset_name = args.preset or SUITES[args.suite].preset
    if preset_name not in cli.PRESETS:
        raise ConfigError(f"unknown preset {preset_name!r}; valid: {', '.join(sorted(cli.PRESETS))}")
    preset = dict(cli.PRESETS[preset_name])
    over = dict(hidden=tuple(args.hidden) if args.hidden else None, batch_size=args.batch_size,
                buffer_size=args.buffer_size, fast_size=args.fast_size, warmup_steps=args.warmup,
                actor_lr=args.actor_lr, critic_lr=args.critic_lr)
    preset.update({k: v for k, v in over.items() if v is not None})
    if args.fast_size is None:
        preset["fast_size"] = max(1, preset["buffer_size"] // 100)
    steps = args.steps
    chunk = args.chunk_steps or max(args.num_envs, min(steps, 1_000 if builtin else 10_000))
    return Config(env=task, method=methods[0], total_steps=steps, num_envs=args.num_envs,
                  updates_per_step=args.updates_per_step, gamma=args.gamma, tau=args.tau,
                  foda_norm=args.foda_norm, learners=frozenset().union(*(LEARNERS[m] for m in methods)),
                  chunk_steps=chunk, eval_episodes=args.eval_episodes or (5 if builtin else 10),
                  brax_backend=args.backend, flat_adam=cli.flat_adam_default(args.flat_adam),
                  matmul_dtype=args.matmul_dtype,
                  update_unroll=args.update_unroll, sample_ahead=args.sample_ahead, **preset).validate()


def variant_name(method: str, eta0: float, sweep_eta0: bool) -> str:
    """Legend/grouping name of a run: the method, or ``foda eta0=5`` in an eta0 sweep."""
    return f"{method} eta0={eta0:g}" if sweep_eta0 and method == "foda" else method


def run_stem(label: Dict[str, object]) -> str:
    """Per-run CSV file stem: ``<method>_seed<k>`` or ``foda_eta0-5_seed<k>`` in a sweep."""
    v = str(label["variant"]).replace(" eta0=", "_eta0-").replace(" ", "_")
    return f"{v}_seed{label['seed']}"


def make_spec(cfg: Config, methods: Sequence[str], eta0s: Sequence[float], seeds: Sequence[int],
              lfiw_temp: float, sweep_eta0: bool = False):
    """RunSpec of methods x eta0 x seeds (eta0 only varies foda); seed s -> PRNGKey(s)."""
    from foda_jax import driver

    labels, hypers = [], []
    for m in methods:
        for e in (eta0s if m == "foda" else eta0s[:1]):
            for s in seeds:
                labels.append({"method": m, "seed": int(s), "eta0": float(e), "lfiw_temp": float(lfiw_temp),
                               "variant": variant_name(m, e, sweep_eta0)})
                hypers.append(hyper_for(m, eta0=e, lfiw_temp=lfiw_temp, foda_norm=cfg.foda_norm))
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray([lab["seed"] for lab in labels]))
    return driver.RunSpec(cfg, labels, driver.stack_hypers(hypers), keys)


def is_host_task(task: str) -> bool:
    """True for tasks stepped on the host (MetaWorld): they use foda_jax.host_loop."""
    return task in sim_names.METAWORLD


def resolve(args, sweep_eta0: bool = False):
    """Fill suite defaults into ``args`` and check them; returns (tasks, methods, eta0s)."""
    suite = SUITES[args.suite]
    tasks = list(args.tasks or suite.tasks)
    methods = list(args.methods or suite.methods)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"unknown method(s) {bad}; valid: {', '.join(METHODS)}")
    if "per" in methods and len(methods) > 1:
        raise ConfigError("method 'per' changes sampling and cannot share a program with other methods")
    if len(set(methods)) != len(methods):
        raise ConfigError(f"duplicate methods in {methods}")
    from foda_jax.envs import valid_names

    unknown = [t for t in tasks if t not in valid_names()]
    if unknown:
        raise ConfigError(f"unknown task(s) {unknown}")
    args.steps = args.steps or suite.steps
    if args.seeds <= 0:
        raise ConfigError(f"--seeds must be positive, got {args.seeds}")
    if args.host_workers is not None and args.host_workers < 0:
        raise ConfigError(f"--host-workers must be >= 0, got {args.host_workers}")
    eta0s = list(args.eta0s) if sweep_eta0 else [args.eta0 or default_eta0(args.foda_norm)]
    if any(not e > 0 for e in eta0s):
        raise ConfigError(f"eta0 must be positive, got {eta0s}")
    if (args.max_minutes or args.resume) and checkpoint_module() is None:
        raise ConfigError("--max-minutes / --resume need foda_jax.checkpoint, which this checkout lacks")
    args.out = args.out or os.path.join("results", "sensitivity" if sweep_eta0 else args.suite)
    return tasks, methods, eta0s


# --- checkpointing -------------------------------------------------------
def checkpoint_module():
    """``foda_jax.checkpoint`` if this checkout has it, else None (no checkpoints then)."""
    try:
        from foda_jax import checkpoint
    except ImportError:
        return None
    return checkpoint


class BudgetCheckpointer:
    """Wraps a checkpoint Manager (or None); past ``deadline`` it saves at the chunk boundary and raises Paused."""

    def __init__(self, inner, deadline: Optional[float]):
        self.inner, self.deadline = inner, deadline

    def latest_step(self):
        """The inner manager's newest checkpoint step (None: none saved, -1: unknown)."""
        return self.inner.latest_step() if hasattr(self.inner, "latest_step") else None

    def maybe_save(self, env_steps: int, state, force: bool = False):
        """Delegate (True if it saved); past the deadline force a save and stop (unless final)."""
        stop = self.deadline is not None and time.time() >= self.deadline and not force
        saved = self.inner is not None and self.inner.maybe_save(env_steps, state, force=force or stop)
        if stop:
            raise Paused(env_steps)
        return saved


def open_checkpoints(task_dir: str, spec, every: int, keep: int, eval_every: int):
    """A ``foda_jax.checkpoint.Manager`` for ``task_dir`` (None without the module).

    Its metadata carries the driver options but no CLI argv, so
    ``python -m foda_jax.train --resume <task_dir>`` can also continue one task.
    """
    ck = checkpoint_module()
    if ck is None:
        return None
    options = {"eval_every": eval_every, "checkpoint_every": every, "keep": keep}
    return ck.Manager(task_dir, spec, every, keep, meta={"options": options})


def restore_checkpoint(task_dir: str, spec):
    """The newest verified state of ``task_dir`` (metrics.csv cut back to it), or None if none."""
    ck = checkpoint_module()
    if ck is None or not os.path.isdir(ck.checkpoint_dir(task_dir)):
        return None
    try:
        r = ck.load(task_dir)
    except ck.CheckpointError as e:
        if "no finished checkpoint" in str(e):
            return None
        raise
    if [dict(lab) for lab in r.spec.labels] != spec.labels:
        raise ConfigError(f"--resume: the checkpoint in {task_dir} holds other runs; rerun the same command")
    dropped = ck.truncate_metrics(task_dir, r.meta)
    print(f"{os.path.basename(task_dir)}: resuming at env step {r.step} (dropped {dropped} metrics "
          "rows logged after that checkpoint)")
    return r.state


# --- one task ------------------------------------------------------------
def task_identity(cfg: Config, spec) -> dict:
    """What must not change between a run and its --resume (config and run labels)."""
    c = dataclasses.asdict(cfg)
    c["learners"] = sorted(cfg.active_learners)
    c["hidden"] = list(cfg.hidden)
    return {"config": c, "labels": spec.labels}


# Config fields that change speed, not results: a --resume may change them
SPEED_ONLY_FIELDS = ("update_unroll", "sample_ahead")


def comparable_identity(identity: dict) -> dict:
    """``identity`` as --resume compares it: speed-only fields dropped, and fields
    added to Config since it was saved filled in at their defaults (older
    results dirs resume as long as what they ran is unchanged)."""
    defaults = json.loads(json.dumps(task_identity(Config(), argparse.Namespace(labels=None))["config"]))
    config = {**defaults, **identity["config"]}
    return {**identity, "config": {k: v for k, v in config.items() if k not in SPEED_ONLY_FIELDS}}


def prepare_task_dir(task_dir: str, identity: dict, resume: bool) -> str:
    """Check ``task_dir`` against ``identity``: returns "done", "resume" or "fresh"."""
    meta = os.path.join(task_dir, "task.json")
    if os.path.exists(meta):
        if not resume:
            raise ConfigError(f"{task_dir} already holds results; pass --resume to continue "
                              "them, or choose another --out")
        with open(meta) as f:
            old = comparable_identity(json.load(f))
        if old != comparable_identity(identity):
            diff = sorted(k for k in set(old["config"]) | set(identity["config"])
                          if old["config"].get(k) != identity["config"].get(k))
            raise ConfigError(f"--resume: {task_dir} was made with other settings "
                              f"(differs in: {', '.join(diff) or 'runs/labels'}); rerun the same command")
        return "done" if os.path.exists(os.path.join(task_dir, "done.json")) else "resume"
    os.makedirs(task_dir, exist_ok=True)
    with open(meta, "w") as f:
        json.dump(identity, f, indent=1)
    return "fresh"


def _clear_logs(task_dir: str) -> None:
    """Remove logs of a start that left no checkpoint (the run restarts from step 0)."""
    for name in ("metrics.csv", "summary.json"):
        p = os.path.join(task_dir, name)
        if os.path.exists(p):
            os.remove(p)
    shutil.rmtree(os.path.join(task_dir, "tb"), ignore_errors=True)


def saved_flat_adam(args, task_dir: str, cfg: Config) -> Config:
    """``cfg`` with the saved task's ``flat_adam`` on a --resume that gives neither --flat-adam nor
    --no-flat-adam (the default depends on the backend, so a resume elsewhere keeps the saved one)."""
    meta = os.path.join(task_dir, "task.json")
    if not args.resume or args.flat_adam is not None or not os.path.exists(meta):
        return cfg
    with open(meta) as f:
        return dataclasses.replace(cfg, flat_adam=bool(json.load(f)["config"].get("flat_adam", False)))


def run_task(args, task: str, methods, eta0s, sweep_eta0: bool, deadline: Optional[float]) -> dict:
    """Train every method x seed of ``task`` in one program; write its CSVs. May raise Paused."""
    from foda_jax import driver, host_loop

    task_dir = os.path.join(args.out, task)
    cfg = saved_flat_adam(args, task_dir, task_config(args, task, methods))
    spec = make_spec(cfg, methods, eta0s, range(args.seed, args.seed + args.seeds), args.lfiw_temp, sweep_eta0)
    status = prepare_task_dir(task_dir, task_identity(cfg, spec), args.resume)
    if status == "done":
        print(f"{task}: finished earlier; skipped")
        with open(os.path.join(task_dir, "done.json")) as f:
            return json.load(f)
    eval_every = args.eval_every or max(cfg.chunk_steps, cfg.total_steps // 20)
    every = args.checkpoint_every or max(cfg.chunk_steps, cfg.total_steps // 10)
    state = restore_checkpoint(task_dir, spec) if status == "resume" else None
    if state is None:
        _clear_logs(task_dir)
    ckpt = open_checkpoints(task_dir, spec, every, args.keep, eval_every)
    print(f"{task}: {spec.num_runs} runs ({', '.join(dict.fromkeys(lab['variant'] for lab in spec.labels))} "
          f"x {args.seeds} seeds) in one program, learners {sorted(cfg.active_learners)}, "
          f"{cfg.total_steps} env steps each, hidden {cfg.hidden}; {jax.devices()[0].platform}")
    runner = functools.partial(host_loop.run, workers=args.host_workers) if is_host_task(task) else driver.run
    try:
        out = runner(spec, task_dir, eval_every=eval_every, progress=not args.no_progress,
                     ckpt=BudgetCheckpointer(ckpt, deadline), state=state)
    finally:
        if ckpt is not None:
            ckpt.close()
        export_runs(task_dir, task)
    done = {k: out.get(k) for k in ("final_eval", "wall_s", "env_steps_per_s", "steady_env_steps_per_s")}
    with open(os.path.join(task_dir, "done.json"), "w") as f:
        json.dump({"labels": spec.labels, **done}, f, indent=1)
    return out


FIRST_COLUMNS = ("task", "variant", "method", "seed", "eta0", "lfiw_temp", "env_steps", "eval_return",
                 "eval_success", "train_return", "train_success")


def export_runs(task_dir: str, task: str) -> List[str]:
    """Split ``task_dir/metrics.csv`` into one CSV per run (``<stem>.csv``); returns the paths.

    Rows repeated by a resume (logged after the last checkpoint, then redone)
    are de-duplicated, keeping the later one.
    """
    import pandas as pd

    src = os.path.join(task_dir, "metrics.csv")
    if not os.path.exists(src):
        return []
    df = pd.read_csv(src)
    df = df.drop_duplicates(subset=["run", "env_steps"], keep="last").sort_values(["run", "env_steps"])
    df.insert(0, "task", task)
    cols = [c for c in FIRST_COLUMNS if c in df] + sorted(c for c in df if c not in FIRST_COLUMNS and c != "run")
    paths = []
    for _, g in df.groupby("run", sort=True):
        label = g.iloc[0].to_dict()
        path = os.path.join(task_dir, run_stem(label) + ".csv")
        g[cols].to_csv(path, index=False)
        paths.append(path)
    return paths


# --- the suite -----------------------------------------------------------
def write_manifest(args, tasks, methods, eta0s, sweep_eta0: bool) -> None:
    """RESULTS_DIR/manifest.json: what plot needs (tasks, variant order, metric), merged over calls."""
    path = os.path.join(args.out, "manifest.json")
    old = {}
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
    variants = [variant_name(m, e, sweep_eta0) for m in methods for e in (eta0s if m == "foda" else eta0s[:1])]
    metaworld = any(is_host_task(t) for t in tasks)
    man = {"suite": args.suite, "tasks": list(dict.fromkeys(old.get("tasks", []) + tasks)),
           "variants": list(dict.fromkeys(old.get("variants", []) + variants)),
           "metric": "eval_success" if metaworld else "eval_return",
           "seeds": args.seeds, "steps": args.steps,
           "command": " ".join(["python -m experiments." + ("sensitivity" if sweep_eta0 else "compare")] + sys.argv[1:])}
    with open(path, "w") as f:
        json.dump(man, f, indent=1)


def run_suite(args, sweep_eta0: bool = False):
    """Run every task of ``args`` (one program each), then draw the plots and tables.

    Returns (exit code, {task: driver summary incl. the final run-stacked "state"}).
    Exit code 0 when every task finished, EXIT_PAUSED when --max-minutes stopped it.
    """
    tasks, methods, eta0s = resolve(args, sweep_eta0)
    deadline = time.time() + 60.0 * args.max_minutes if args.max_minutes else None
    os.makedirs(args.out, exist_ok=True)
    write_manifest(args, tasks, methods, eta0s, sweep_eta0)
    results, paused = {}, None
    for task in tasks:
        if deadline is not None and time.time() >= deadline:
            paused = f"before {task}"
            break
        try:
            results[task] = run_task(args, task, methods, eta0s, sweep_eta0, deadline)
        except Paused as p:
            paused = f"{task} at env step {p.args[0]}"
            break
    if not args.no_plots:
        from experiments import plot

        try:
            for path in plot.redraw(args.out, reps=args.bootstrap_reps):
                print(f"wrote {path}")
        except (FileNotFoundError, ValueError) as e:
            print(f"no plots yet: {e}")
    if paused:
        print(f"paused ({paused}) after {args.max_minutes} min; state saved. Rerun the same "
              "command with --resume to continue.")
        return EXIT_PAUSED, results
    print(f"all {len(tasks)} task(s) done; results in {args.out}")
    return 0, results


def main(argv: Optional[List[str]] = None, sweep_eta0: bool = False, prog_parser=None) -> int:
    """Entry point: parse flags, run the suite; one-line errors (exit 2, non-finite 3)."""
    from foda_jax import driver

    args = (prog_parser or parser()).parse_args(argv)
    try:
        compile_cache.enable(args.compile_cache)
        if getattr(args, "measure_cost", False):
            return measure_cost(args)
        return run_suite(args, sweep_eta0)[0]
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except driver.NonFiniteError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


# --- the shared program's cost -------------------------------------------
class TimedProgram:
    """The compiled chunk of ``methods`` x seeds on ``task``, past warm-up, ready to time."""

    def __init__(self, args, task: str, methods, eta0s):
        from foda_jax import driver
        from foda_jax.agent import build

        cfg = dataclasses.replace(task_config(args, task, methods), warmup_steps=0)
        spec = make_spec(cfg, methods, eta0s, range(args.seed, args.seed + args.seeds), args.lfiw_temp)
        self.name, self.runs, self.learners = "+".join(methods), spec.num_runs, sorted(cfg.active_learners)
        self.updates = max(1, cfg.chunk_steps // cfg.num_envs) * cfg.updates_per_iter  # per run and chunk
        progs = driver.Programs(build(cfg), max(1, cfg.chunk_steps // cfg.num_envs), cfg.eval_episodes)
        self.chunk = progs.chunk
        self.state, m = self.chunk(progs.init(spec.keys, spec.hypers))  # compiles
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
    tasks, methods, eta0s = resolve(args)
    if is_host_task(tasks[0]):
        raise ConfigError("--measure-cost needs a jittable task (the host loop is env-bound)")
    progs = [TimedProgram(args, tasks[0], [m], eta0s) for m in methods]
    progs.append(TimedProgram(args, tasks[0], methods, eta0s))
    for _ in range(rounds):
        for p in progs:
            p.time_chunk()
    shared = progs[-1]
    print(f"{tasks[0]}, hidden {task_config(args, tasks[0], methods).hidden}, batch "
          f"{task_config(args, tasks[0], methods).batch_size}, {args.seeds} seed(s) per method, "
          f"{jax.devices()[0].platform}, best of {rounds} chunks of {progs[0].updates} updates:")
    print("| program | runs | learners | updates/s per run | run-updates/s (all runs) | "
          "compute per run-update in the shared program |")
    print("|---|---|---|---|---|---|")
    for p in progs:
        r = p.per_run_rate()
        print(f"| {p.name} | {p.runs} | {','.join(p.learners) or '-'} | {r:.3g} | {r * p.runs:.3g} | "
              f"{r * p.runs / (shared.per_run_rate() * shared.runs):.2f}x |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
