"""A run directory's lifecycle, once for ``foda-train`` and a comparison's task folders.

A run directory (``--run-dir``, or a suite's ``RESULTS_DIR/<task>/``) is made and
checked (:func:`check`, :func:`make`), locked (:func:`take_lock`), refused when
a fresh run would write over a run (:func:`refuse_existing`); a fresh run's
agent is built after the pre-flight memory check (:func:`checked_agent`); its
checkpoints carry the run options and the layout (:func:`open_checkpoints`);
it trains in the scan loop or the host loop (:func:`train`). A resume cuts the
directory back to its checkpoint (:func:`cut_back`); a directory killed before
its first checkpoint is :func:`restartable`; one whose newest checkpoint is its
last step is :func:`complete`. The flags that choose all this are the callers'
(:mod:`foda_jax.launch` for the CLI, :mod:`foda_jax.compare` for a suite).
"""
from __future__ import annotations

import os
from typing import List, Optional, Tuple

from foda_jax import layout as layouts
from foda_jax.agent import build
from foda_jax.config import ConfigError
from foda_jax.errors import one_line
from foda_jax.runner.rundir import failures, lock, repair
from foda_jax.runner import options as run_options
from foda_jax.runner.groups import groups_of
from foda_jax.runner.memory import check_memory


def check(run_dir: str) -> None:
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


def make(run_dir: str) -> str:
    """Create ``run_dir`` (and parents); a one-line ConfigError if the file system refuses."""
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"--run-dir {run_dir}: cannot create it ({e.strerror})") from None
    return run_dir


def take_lock(run_dir: str) -> lock.RunLock:
    """Take the run directory's writer lock (LockError, one line, if another process holds it)."""
    try:
        return lock.acquire(run_dir, note=print)
    except PermissionError as e:
        raise ConfigError(f"{run_dir}: cannot write its lock file ({e.strerror})") from None


def refuse_existing(run_dir: str) -> None:
    """A fresh run never writes into a directory that already holds a run (or is being written)."""
    lock.refuse_if_held(run_dir)
    for name in ("checkpoints", "metrics.csv"):
        if os.path.exists(os.path.join(run_dir, name)):
            raise ConfigError(f"{run_dir} already holds a run ({name}); continue it with "
                              f"--resume {run_dir} or choose another --run-dir")


def checked_agent(cfg, layout, labels, devices: list):
    """The agent of a fresh run of ``labels`` over ``devices`` (it builds the env: once per run),
    after the pre-flight memory check of each device's share of the runs (run groups only count
    on one device)."""
    agent = build(cfg, layout=layout)
    grouped = len(devices) == 1 and groups_of(agent.layout, labels) is not None
    check_memory(cfg, len(labels) // len(devices), agent.spec, grouped=grouped)
    return agent


def open_checkpoints(run_dir: str, run_spec, options, layout, argv: Optional[List[str]] = None):
    """A :class:`foda_jax.runner.rundir.checkpoint.Manager` for ``run_dir``: its metadata carries the run
    ``options`` and the ``layout`` (the run's identity beside its Config and labels), and the
    command line ``argv`` that made it, if one did (a suite's task has none, so
    ``foda-train --resume <task_dir>`` accepts only the resumable flags there)."""
    from foda_jax.runner.rundir import checkpoint  # imports orbax: only once the input is known to be good

    meta = {"options": run_options.to_dict(options), "layout": layouts.to_dict(layout),
            **({"argv": argv} if argv is not None else {})}
    return checkpoint.Manager(run_dir, run_spec, options.checkpoint_every, options.keep, meta=meta)


def train(run_spec, agent, run_dir: str, options, ckpt, tracker=None, stop=None, state=None) -> dict:
    """Run the scan loop (or, for a task stepped on the host, MetaWorld, the host loop) from
    ``state`` (None: env step 0) with the checkpoints ``ckpt`` (the caller closes it); the loop's summary."""
    from foda_jax.envs import registry
    from foda_jax.runner import loop

    run = loop.run
    if registry.family_of(run_spec.cfg.env) == "host":  # MetaWorld steps on the host CPU: same learning step
        from foda_jax.runner import host_loop
        run = host_loop.run
    return run(run_spec, run_dir, options, ckpt=ckpt, state=state, agent=agent, tracker=tracker, stop=stop)


def cut_back(run_dir: str, restored) -> Tuple[List[int], int]:
    """Cut ``run_dir`` back to the checkpoint ``restored`` resumes from: newer checkpoints (and
    exports) moved to ``discarded/``, metrics.csv's rows logged after it dropped; returns
    (the moved checkpoint steps, the number of rows dropped). A metrics.csv modified since the
    checkpoint is refused before anything moves."""
    from foda_jax.runner.rundir import checkpoint

    checkpoint.check_metrics(run_dir, restored.meta)
    moved = checkpoint.discard_after(run_dir, restored.step)
    return moved, checkpoint.truncate_metrics(run_dir, restored.meta)


def restartable(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a run with no finished checkpoint (its first process was killed early)."""
    from foda_jax.runner.rundir import checkpoint

    if not os.path.isdir(run_dir) or not any(os.path.exists(os.path.join(run_dir, n))
                                             for n in (repair.RUN_INFO, repair.METRICS)):
        return False
    return not failures.has_finished_checkpoint(checkpoint.checkpoint_dir(run_dir))


def complete(run_dir: str, meta: dict, total_steps: int) -> str:
    """A run whose newest checkpoint (metadata ``meta``) is its last step: write summary.json if a
    kill prevented it (from metrics.csv); returns the line saying what was done."""
    step = meta["env_steps"]
    if os.path.exists(os.path.join(run_dir, repair.SUMMARY)):
        return (f"{run_dir}: complete at env step {step} of {total_steps}; nothing to do "
                f"(pass --steps to extend it)")
    try:
        summary = repair.summary_from_metrics(run_dir, meta["labels"], step)
    except (KeyError, ValueError) as e:
        raise ConfigError(f"{run_dir}: complete, but summary.json is missing and metrics.csv cannot "
                          f"rebuild it ({one_line(e)})") from None
    repair.write_summary(run_dir, summary)
    return (f"{run_dir}: complete at env step {step} of {total_steps}; wrote the missing summary.json "
            f"(final eval returns from metrics.csv)")
