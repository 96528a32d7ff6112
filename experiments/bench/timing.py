"""Timing a jitted function: untimed warm-up calls, then the median of timed ones, as a result row."""
from __future__ import annotations

import statistics
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from foda_jax import train


def measure(fn: Callable, state: Any, repeats: int) -> Tuple[Any, float, List[float]]:
    """Call ``state = fn(state)[0]`` twice untimed, then ``repeats`` times timed.

    Returns (final state, wall seconds of the first call (compile included),
    the timed calls' seconds). Every call is waited for with
    ``jax.block_until_ready`` on its whole output.
    """
    t0 = time.perf_counter()
    state = jax.block_until_ready(fn(state))[0]
    first = time.perf_counter() - t0
    state = jax.block_until_ready(fn(state))[0]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(state))[0]
        times.append(time.perf_counter() - t0)
    return state, first, times


def cache_size(fn: Callable) -> Optional[int]:
    """Number of compiled variants in jitted ``fn``'s cache (1 = never retraced)."""
    try:
        return int(fn._cache_size())
    except AttributeError:  # not a jax.jit object
        return None


def rate_row(section: str, name: str, settings: Dict[str, Any], work: float, unit: str,
             first: float, times: Sequence[float], fn: Callable, **extra) -> Dict[str, Any]:
    """A result row: ``work`` units per timed call -> median / min / max rates."""
    med = statistics.median(times)
    row = dict(section=section, name=name, status="ok", unit=unit, value=work / med,
               min=work / max(times), max=work / min(times), median_s=med, times_s=list(times),
               first_call_s=first, cache_size=cache_size(fn), settings=settings)
    row.update(extra)
    if row["cache_size"] not in (None, 1):
        row["status"] = f"ok (RETRACED: {row['cache_size']} cache entries)"
    return row


def eager(fn: Callable) -> Callable:
    """``fn`` run op by op, its outputs copied so no two leaves share a buffer (donation-safe)."""
    def run(*args):
        return jax.tree_util.tree_map(lambda x: x.copy(), fn(*args))
    return run


def stack_runs(state: train.TrainState, keys: jax.Array) -> train.TrainState:
    """``len(keys)`` copies of one run's state along a new leading axis, each with its own key.

    A cheap stand-in for a vmapped init when initial states are built eagerly
    (quick mode): throughput does not depend on the initial weights.
    """
    n = keys.shape[0]
    runs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), state)
    return runs.replace(key=jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))
