"""Which scan iterations of a run do what: warm-up and a chunk's phase.

An iteration is ``num_envs`` env steps. The first ``warmup_steps`` env steps act
uniformly at random and do not learn (:func:`warming_up`); a chunk whose
iterations are all before or all after that point compiles the test away
(:data:`PHASES`, :func:`chunk_phase`). Work due on only some iterations runs
as a real branch by :func:`foda_jax.branches.branch_per_run`.
"""
from __future__ import annotations

from foda_jax.config import Config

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
