"""The command-line flags shared by ``python -m foda_jax.train`` and the method comparison.

One flag builder (:func:`add_run_flags`), one Config-from-flags
(:func:`config_from_args`), one run grid (:func:`grid`), one validation
(:func:`check_args`) and the one list of what a ``--resume`` may change
(:data:`RESUMABLE_FLAGS`, :data:`RESUME_OPTIONS`), so both entry points take
the same flags with the same defaults and build the same Config from them.
"""
from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional, Sequence

from foda_jax import flag_types as types
from foda_jax import layout as layouts
from foda_jax.config import (LEARNERS, MATMUL_DTYPES, METHODS, RESUMABLE_FIELDS, TRAIN_METRICS, Config, ConfigError,
                             check_float32, check_limits, default_eta0)
from foda_jax.runner import options as run_options
from foda_jax.runner import sharding
from foda_jax.runner.options import RunOptions
from foda_jax.runner.spec import RunSpec, labels, run_spec

CHECKPOINT_CHUNKS = 5  # default --checkpoint-every: this many chunks
BUILTIN_TASKS = ("pendulum", "pointmass")

PRESETS = {
    # the CPU default: small nets, short run, learns pendulum in minutes
    "cpu": dict(hidden=(64, 64), batch_size=128, buffer_size=100_000, fast_size=1_000,
                warmup_steps=1_000, actor_lr=3e-4, critic_lr=3e-4),
    # the paper's DMC settings, from the authors' code (docs/methods.md)
    "paper": dict(hidden=(1024, 1024), batch_size=256, buffer_size=1_000_000, fast_size=10_000,
                  warmup_steps=10_000, actor_lr=3e-4, critic_lr=1e-4),
    # the documented cheaper preset: paper settings with 256x256 networks
    "small": dict(hidden=(256, 256), batch_size=256, buffer_size=1_000_000, fast_size=10_000,
                  warmup_steps=10_000, actor_lr=3e-4, critic_lr=1e-4),
}

# The flag of each Config field a resumed run may change (config.RESUMABLE_FIELDS).
RESUMABLE_FLAGS = {("steps" if field == "total_steps" else field): field for field in RESUMABLE_FIELDS}
# The flags of the Layout fields (each named as its field): a resume applies its field's rule
# (foda_jax.layout.resumed), not the Config's.
LAYOUT_FLAGS = layouts.FIELDS
# Flags of how this process runs, not of what the run computes or records (the process options,
# foda_jax.runner.options.PROCESS, and three of the CLI's): a resume may give them, and so may the
# restart of a run killed before its first checkpoint (which starts its saved command line again).
PROCESS_FLAGS = ("resume", "compile_cache", "save_on_stop_after",
                 *(run_options.FLAGS[f] for f in run_options.PROCESS))
# Flags a --resume may give besides the resumable Config and Layout fields': those and the saved
# options' (foda_jax.runner.options.SAVED), where the run continues and what it reports to.
RESUME_OPTIONS = (*PROCESS_FLAGS, "resume_step", "run_dir", "track", "wandb_project", "wandb_entity",
                  *(run_options.FLAGS[f] for f in run_options.SAVED))
SAVE_ON_STOP_AFTER_S = 60.0  # default --save-on-stop-after
# Flags this foda_jax no longer has (none takes a value): a saved command line parses without them.
REMOVED_FLAGS = ("--merge-rows", "--no-merge-rows", "--critics-apart", "--no-critics-apart")


def without_removed_flags(argv: Sequence[str]) -> List[str]:
    """A saved command line ``argv`` without :data:`REMOVED_FLAGS`, so that it parses again
    (what they chose ran as now: ``foda_jax.runner.rundir.checkpoint.REMOVED_FIELDS``)."""
    return [a for a in argv if a not in REMOVED_FLAGS]
INT32 = (-2 ** 31, 2 ** 31 - 1)  # seeds become int32 PRNG seeds


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the description's layout and appends ``(default: X)`` to a flag's help unless the
    help already says its default or there is none to say (None, False, suppressed)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "default" in text or default is None or default is False or default is argparse.SUPPRESS:
            return text
        if isinstance(default, (list, tuple)):
            default = ",".join(map(str, default))
        return f"{text} (default: {str(default).replace('%', '%%')})"


def task_name(text: str) -> str:
    """argparse type of a task name: ours for any accepted spelling (``CheetahRun`` ->
    ``cheetah-run``, ``reach-v3`` -> ``reach``); an unknown name is kept, to be refused
    with the registry's one-line message when the Config is built."""
    from foda_jax.envs import registry

    return registry.lookup(text) or text


TASK_NAME_HELP = ("our name or the simulator's own (MuJoCo Playground's CheetahRun, MetaWorld's reach-v3); "
                  "configs, run directories and tables store ours (docs/environments.md)")


def csv_list(kind):
    """argparse type: a comma-separated list of ``kind`` values."""
    def parse(text: str) -> list:
        """Split ``text`` on commas and convert every item."""
        try:
            return [kind(x) for x in text.split(",") if x]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list, got {text!r}")
    return parse


SECTIONS = ("task and method", "training", "evaluation and logging", "checkpoints", "performance")


def argument_sections(p: argparse.ArgumentParser) -> dict:
    """``p``'s --help sections (:data:`SECTIONS`), each an argparse group, made once per parser."""
    if not hasattr(p, "_foda_sections"):
        p._foda_sections = {name: p.add_argument_group(name) for name in SECTIONS}
    return p._foda_sections


def add_run_flags(p: argparse.ArgumentParser, method_default: str, steps_default: str, run_dir_default: str) -> None:
    """Every flag of a training run shared by the CLI and the comparison (sizes, schedule,
    method grid, outputs, devices, speed options), section by section. The ``*_default`` texts
    say what the defaults of ``--method``, ``--steps`` and ``--run-dir`` are for ``p``'s program."""
    g = argument_sections(p)
    _method_flags(g["task and method"], method_default)
    _training_flags(g["training"], steps_default)
    _performance_flags(g["performance"])
    _output_flags(g["evaluation and logging"], run_dir_default)
    _checkpoint_flags(g["checkpoints"])
    # test hook (docs/runs.md): NaN rewards from this env step on, of these runs (default: all)
    p.add_argument("--debug-nan-at-step", type=types.integer, default=-1, help=argparse.SUPPRESS)
    p.add_argument("--debug-nan-runs", type=types.integer_list, default=(), help=argparse.SUPPRESS)

def _method_flags(s, method_default: str) -> None:
    """Add the task-and-method section: the method grid and its scalars to the argument group ``s``."""
    s.add_argument("--method", type=csv_list(str), default=None,
      help=f"comma list of {','.join(METHODS)}; all share one program (default: {method_default})")
    s.add_argument("--num-seeds", type=types.integer, default=1, help="seeds per grid point, vmapped in one program")
    s.add_argument("--seed", type=types.integer, default=0, help="first seed")
    s.add_argument("--eta0", type=types.positive_list, default=None,
      help="FoDA eta0, a comma list sweeps it in one program (default: 10; 7.5 with --foda-norm=code)")
    s.add_argument("--lfiw-temp", type=types.positive_list, default=[5.0], help="LFIW temperature T, a comma list sweeps it")
    s.add_argument("--foda-norm", choices=["paper", "code"], default="paper", help="FoDA eta normalisation")
    s.add_argument("--lr-refresh-steps", type=types.integer, default=Config.lr_refresh_steps,
      help="foda-lr: env steps between refreshes of the buffer's prefix log-ratio (docs/methods.md)")
    s.add_argument("--lr-gap-steps", type=types.integer, default=Config.lr_gap_steps,
      help="foda-lr: env steps between the pi_old snapshot and the refresh (the policy change measured)")
    s.add_argument("--backend", default="mjx", help="Brax backend (mjx, generalized, positional, spring)")

def _training_flags(s, steps_default: str) -> None:
    """Add the training section: sizes, schedule, learning rates to the argument group ``s``."""
    s.add_argument("--steps", type=types.integer, default=None, help=f"env steps per run (default: {steps_default})")
    s.add_argument("--num-envs", type=types.integer, default=1, help="parallel envs per run")
    s.add_argument("--updates-per-step", type=types.nonnegative, default=1.0, help="gradient updates per env step")
    s.add_argument("--preset", choices=sorted(PRESETS), default=None,
      help="size preset (default: cpu for builtin tasks, paper for simulators)")
    s.add_argument("--hidden", type=types.integer_list, default=None, help="hidden sizes, e.g. 256,256 (default: the preset's)")
    s.add_argument("--batch-size", type=types.integer, default=None, help="minibatch size N (default: the preset's)")
    s.add_argument("--buffer-size", type=types.integer, default=None, help="replay buffer capacity (default: the preset's)")
    s.add_argument("--fast-size", type=types.integer, default=None, help="LFIW fast window K (default: buffer size / 100)")
    s.add_argument("--warmup", type=types.integer, default=None, help="random-action env steps before learning (default: the preset's)")
    s.add_argument("--actor-lr", type=types.positive, default=None, help="actor and temperature learning rate (default: the preset's)")
    s.add_argument("--critic-lr", type=types.positive, default=None, help="critic and auxiliary nets' learning rate (default: the preset's)")
    s.add_argument("--gamma", type=types.number, default=0.99, help="discount factor")
    s.add_argument("--tau", type=types.number, default=0.005, help="target network Polyak rate")
    s.add_argument("--stop-on-diverge", action="store_true",
      help="stop every run (exit 3) when one goes non-finite; default: that run is frozen and recorded, "
           "the others go on, exit 3 only if every run diverges (docs/runs.md)")

def _performance_flags(s) -> None:
    """Add the performance section: layout, chunk length, caches, devices to the argument group ``s``."""
    s.add_argument("--flat-adam", action=argparse.BooleanOptionalAction, default=None,
      help="Adam over raveled parameters (same maths, fewer kernels); unset: on where JAX's backend is "
           "a GPU, off on the CPU (docs/performance.md)")
    s.add_argument("--concurrent-kernels", action=argparse.BooleanOptionalAction, default=None,
      help="compile with XLA's concurrent GPU command buffers (an update's independent kernels overlap; "
           "the same maths); unset: on where JAX's backend is a GPU (docs/performance.md)")
    s.add_argument("--group-runs", action=argparse.BooleanOptionalAction, default=None,
      help="in a program of several methods, train each group of runs with its methods' learners only "
           "(sac | lfiw, remert | foda) rather than every run with all of them (the same updates); "
           "unset: on where JAX's backend is the CPU (docs/performance.md)")
    s.add_argument("--matmul-dtype", choices=list(MATMUL_DTYPES), default="float32",
      help="dtype of the networks' matmuls (bfloat16: bf16 matmuls, float32 parameters and losses)")
    s.add_argument("--train-metrics", choices=list(TRAIN_METRICS), default=None,
      help="training metrics of an iteration of several updates: the mean over its updates, or its last "
           "update's (fewer kernels; the training itself is the same) (default: mean)")
    s.add_argument("--chunk-steps", type=types.integer, default=None,
      help="env steps per jitted chunk (default: 1000 on builtin tasks, 10000 otherwise, at most --steps)")
    s.add_argument("--compile-cache", default=None, metavar="DIR",
      help="XLA compilation cache ('off' to disable; default: $JAX_COMPILATION_CACHE_DIR or ~/.cache/foda_jax/xla)")
    s.add_argument("--precompile", action="store_true",
      help="compile every chunk program and the evaluation in background threads from launch, beside the init "
           "program, instead of each when first used (same training; faster on a GPU host, slower on a 2-core CPU; "
           "docs/performance.md)")
    s.add_argument("--host-workers", type=types.integer, default=None, metavar="N",
      help="MetaWorld: step the runs' envs in N worker processes (default: one per CPU, each stepping an equal "
           "share of all runs' envs; 0: in this process; same results)")
    s.add_argument("--devices", type=sharding.parse_devices, default="all",
      help="shard the runs over 'all' local devices (as many as divide the runs) or the first N (docs/scaling.md)")

def _output_flags(s, run_dir_default: str) -> None:
    """Add the evaluation-and-logging section: evaluation, outputs, trackers to the argument group ``s``."""
    s.add_argument("--eval-every", type=types.integer, default=None, help="env steps between evaluations (default: steps/20, at least a chunk)")
    s.add_argument("--eval-episodes", type=types.integer, default=None, help="episodes per evaluation (default: 5 on builtin tasks, 10 otherwise)")
    s.add_argument("--run-dir", default=None, help=f"output directory (default: {run_dir_default})")
    s.add_argument("--keep-policies", type=types.integer, default=3, metavar="K",
      help="policy-only exports kept per run at RUN_DIR/policies/ besides its best by eval return "
           "(0: none; docs/policies.md)")
    s.add_argument("--track", action="store_true", help="log to Weights & Biases too (needs the wandb package; docs/logs.md)")
    s.add_argument("--wandb-project", default="foda_jax", help="with --track: the W&B project")
    s.add_argument("--wandb-entity", default=None, help="with --track: the W&B entity (team or user; default: wandb's)")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")

def _checkpoint_flags(s) -> None:
    """Add the checkpoints section to the argument group ``s``."""
    s.add_argument("--checkpoint-every", type=types.integer, default=None,
      help=f"env steps between checkpoints (default: {CHECKPOINT_CHUNKS} chunks; 0: only at the end)")
    s.add_argument("--keep", type=types.integer, default=3, help="checkpoints kept")


def methods_of(args, default: Sequence[str] = ("foda",)) -> List[str]:
    """The methods of ``--method`` (``default`` if not given), checked: known, no duplicate,
    and 'per' alone (it changes sampling)."""
    methods = list(args.method or default)
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"unknown method {bad[0]!r}; valid: {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise ConfigError(f"duplicate methods in {','.join(methods)}")
    if len(methods) > 1 and "per" in methods:
        raise ConfigError("method 'per' changes sampling and cannot share a program with other methods")
    return methods


def eta0s_of(args) -> List[float]:
    """The eta0 values of ``--eta0`` (default: that of ``--foda-norm``), each positive."""
    eta0s = list(args.eta0 or [default_eta0(args.foda_norm)])
    if any(not e > 0 for e in eta0s):
        raise ConfigError(f"eta0 must be positive, got {eta0s}")
    return eta0s


def check_utf8_path(flag: str, path) -> None:
    """Refuse a path with bytes that are not UTF-8 (ConfigError, one line): checkpoints are
    written by tensorstore, which takes UTF-8 paths only. None or a bool (a switch): nothing."""
    if not isinstance(path, str):
        return
    try:
        os.path.abspath(path).encode("utf-8")  # the working directory's part too
    except UnicodeEncodeError:
        shown = os.fsencode(os.path.abspath(path)).decode("utf-8", "backslashreplace")
        raise ConfigError(f"{flag} {shown}: the path is not valid UTF-8, and checkpoints need a UTF-8 "
                          f"path; choose another") from None


def check_args(args) -> None:
    """Refuse non-positive counts among the flags that are not Config fields, and ``--eta0`` /
    ``--lfiw-temp`` values that float32 cannot divide by, and run directories whose path is
    not UTF-8 (ConfigError, one line)."""
    for name in ("run_dir", "resume"):
        check_utf8_path(f"--{name.replace('_', '-')}", getattr(args, name, None))
    for name in ("eta0", "lfiw_temp"):  # the program holds 1/eta0 and divides logits by T, in float32
        for value in getattr(args, name, None) or ():
            check_float32(f"--{name.replace('_', '-')}", value)
    if args.num_seeds <= 0:
        raise ConfigError(f"--num-seeds must be positive, got {args.num_seeds}")
    last = args.seed + args.num_seeds - 1
    if args.seed < INT32[0] or last > INT32[1]:
        raise ConfigError(f"--seed {args.seed} is out of range: the seeds ({args.seed}..{last}) must lie in "
                          f"{INT32[0]}..{INT32[1]}")
    for name in ("eval_every", "eval_episodes", "chunk_steps"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {value}")
    if args.checkpoint_every is not None and args.checkpoint_every < 0:
        raise ConfigError(f"--checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if args.keep < 1:
        raise ConfigError(f"--keep must be >= 1, got {args.keep}")
    if args.keep_policies < 0:
        raise ConfigError(f"--keep-policies must be >= 0, got {args.keep_policies}")
    if args.track:
        from foda_jax.runner.report import tracking

        tracking.require_wandb()  # before anything runs
    if args.host_workers is not None and args.host_workers < 0:
        raise ConfigError(f"--host-workers must be >= 0, got {args.host_workers}")


def config_from_args(args, env: str, methods: Sequence[str], default_steps: Optional[int] = None) -> Config:
    """The validated static Config of ``env``'s program for ``methods`` (learners: their union).

    Sizes come from ``--preset`` (default: cpu on builtin tasks, paper
    otherwise) with the size flags on top. ``--steps`` defaults to
    ``default_steps``, else 20000 on builtin tasks and 1M otherwise.
    How its programs compile is :func:`layout_from_args`.
    """
    from foda_jax.envs import registry

    try:
        env = registry.canonical(env)  # the simulators' own spellings become ours
    except registry.UnknownEnvError as e:
        raise ConfigError(str(e)) from None
    builtin = env in BUILTIN_TASKS
    preset = dict(PRESETS[args.preset or ("cpu" if builtin else "paper")])
    over = dict(hidden=tuple(args.hidden) if args.hidden else None, batch_size=args.batch_size,
                buffer_size=args.buffer_size, fast_size=args.fast_size, warmup_steps=args.warmup,
                actor_lr=args.actor_lr, critic_lr=args.critic_lr)
    preset.update({k: v for k, v in over.items() if v is not None})
    if args.fast_size is None:
        preset["fast_size"] = max(1, preset["buffer_size"] // 100)
    steps = args.steps if args.steps is not None else default_steps or (20_000 if builtin else 1_000_000)
    cfg = Config(env=env, method=methods[0], total_steps=steps, num_envs=args.num_envs,
                 updates_per_step=args.updates_per_step, gamma=args.gamma, tau=args.tau,
                 foda_norm=args.foda_norm, lr_refresh_steps=args.lr_refresh_steps,
                 lr_gap_steps=args.lr_gap_steps,
                 learners=frozenset().union(*(LEARNERS[m] for m in methods)),
                 brax_backend=args.backend, matmul_dtype=args.matmul_dtype, **preset)
    return check_limits(cfg)


def options_from_args(args, cfg: Config) -> RunOptions:
    """The validated RunOptions of the parsed flags for ``cfg``'s run: each flag's value, else its
    default (the chunk, evaluation and checkpoint defaults follow ``cfg``: :func:`option_defaults`)."""
    given = run_options.from_flags(vars(args))
    derived = option_defaults(cfg, given.get("chunk_steps"))
    values = {k: derived[k] if v is None and k in derived else v for k, v in given.items()}
    return RunOptions(**values).validate()


def option_defaults(cfg: Config, chunk_steps: Optional[int] = None) -> dict:
    """The defaults of the saved options that follow ``cfg``: ``chunk_steps`` 1000 env steps on
    builtin tasks and 10000 otherwise (at most the run, at least an iteration), ``eval_episodes``
    5 / 10, ``eval_every`` a twentieth of the run (at least a chunk, ``chunk_steps`` if given),
    ``checkpoint_every`` :data:`CHECKPOINT_CHUNKS` chunks."""
    builtin = cfg.env in BUILTIN_TASKS
    chunk = chunk_steps or max(cfg.num_envs, min(cfg.total_steps, 1_000 if builtin else 10_000))
    return {"chunk_steps": chunk, "eval_episodes": 5 if builtin else 10,
            "eval_every": default_eval_every(chunk, cfg.total_steps), "checkpoint_every": CHECKPOINT_CHUNKS * chunk}


def layout_from_args(args, like: Optional[layouts.Layout] = None) -> layouts.Layout:
    """The resolved Layout of the layout flags (``--flat-adam``, ``--concurrent-kernels``,
    ``--group-runs``, ``--train-metrics``): a flag left unset takes ``like``'s value where it
    holds one (a restarted run's), else the backend's (:func:`foda_jax.layout.resolve`)."""
    return layouts.resolve(layouts.Layout(**{name: getattr(args, name) for name in LAYOUT_FLAGS}), like)


def warmup_warning(cfg: Config) -> Optional[str]:
    """One line when ``cfg``'s run ends inside its random warm-up (so it makes no gradient update,
    and its losses are all NaN), else None. Printed when training starts (after every check of
    the input, so that bad input still gets one line alone)."""
    if cfg.warmup_steps < cfg.total_steps or cfg.updates_per_iter == 0:
        return None
    return (f"warning: the run's {cfg.total_steps} env steps end inside its {cfg.warmup_steps} random warm-up "
            "steps, so it makes no gradient update (its losses stay NaN); lower --warmup or raise --steps")


def grid(args, cfg: Config, methods: Sequence[str], variants: bool = False, sweep_eta0: bool = False) -> RunSpec:
    """The RunSpec of methods x eta0 x T x seeds (eta0 varies only foda; the ablations foda-c and foda-v
    take ``cfg.foda_norm``'s default eta0 in a sweep, :func:`foda_jax.runner.spec.method_eta0s`);
    seed s -> PRNGKey(s)."""
    seeds = range(args.seed, args.seed + args.num_seeds)
    return run_spec(cfg, labels(methods, eta0s_of(args), args.lfiw_temp, seeds, variants, sweep_eta0,
                                foda_norm=cfg.foda_norm))


def default_eval_every(chunk_steps: int, total_steps: int) -> int:
    """A twentieth of the run, at least one chunk."""
    return max(chunk_steps, total_steps // 20)


def is_host_task(env: str) -> bool:
    """True for tasks stepped on the host (MetaWorld): they run in :mod:`foda_jax.runner.host_loop`."""
    from foda_jax.envs import registry

    return registry.family_of(env) == "host"
