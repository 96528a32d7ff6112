"""Which scan iterations of a run do what: warm-up, a chunk's phase, work due on some iterations.

An iteration is ``num_envs`` env steps. The first ``warmup_steps`` env steps act
uniformly at random and do not learn (:func:`warming_up`); a chunk whose
iterations are all before or all after that point compiles the test away
(:data:`PHASES`, :func:`chunk_phase`). :func:`branch_per_run` runs work due
on some iterations as a real branch, also under the runner's vmap over runs.
"""
from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from foda_jax.config import Config
from foda_jax.envs import wrapper

Array = jax.Array


PHASES = ("any", "warmup", "learning")  # what a chunk's iterations are known to be (see chunk.make_chunk)


def check_phase(phase: str) -> None:
    """ValueError unless ``phase`` is one of :data:`PHASES`."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")


def warming_up(cfg: Config, step):
    """The warm-up test: whether scan iteration ``step`` (int32 [], traced or not) is before
    ``cfg.warmup_steps`` env steps (it acts uniformly at random and does not learn)."""
    return step * cfg.num_envs < cfg.warmup_steps


def first_learning_iter(cfg: Config) -> int:
    """Index of the first scan iteration that learns (the first for which :func:`warming_up`
    is false): ceil(warmup_steps / num_envs)."""
    return -(-cfg.warmup_steps // cfg.num_envs)


def iters_total(cfg: Config) -> int:
    """Scan iterations of a whole run (one iteration = ``num_envs`` env steps), at least 1."""
    return max(1, cfg.total_steps // cfg.num_envs)


def chunk_phase(cfg: Config, it: int, n: int) -> str:
    """The :data:`PHASES` entry of iterations ``[it, it + n)``: "warmup" if none of them
    learns, "learning" if all do, else "any"."""
    first = first_learning_iter(cfg)
    if it >= first:
        return "learning"
    if it + n <= first:
        return "warmup"
    return "any"


def branch_per_run(due: Array, run_axis: Optional[str], when_due: Callable, otherwise: Callable, state):
    """``when_due(state)`` where ``due`` [] (per run) holds, else ``otherwise(state)``: one
    ``lax.cond``, kept a real branch under the run vmap by testing "some run is due" and
    selecting per run inside it (as :func:`foda_jax.train.learning.learn_many` does for warm-up)."""
    if run_axis is None:
        return jax.lax.cond(due, when_due, otherwise, state)

    def per_run(s):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(due, a, b), when_due(s), otherwise(s))
    return jax.lax.cond(wrapper.any_over_runs(due, run_axis), per_run, otherwise, state)
