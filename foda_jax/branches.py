"""Work due on some iterations as one real branch, also under the runner's vmap over runs.

A ``lax.cond`` on a per-run predicate becomes a select of both sides under
``vmap`` (both are computed every iteration). :func:`branch_per_run` keeps
it a branch by testing "some run is due" (unbatched over the run axis,
:func:`foda_jax.envs.wrapper.any_over_runs`) and selecting per run inside
it. The learning step (a diverged run's frozen learners) and foda-lr's
buffer refresh use it.
"""
from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp

from foda_jax.envs import wrapper

Array = jax.Array


def branch_per_run(due: Array, run_axis: Optional[str], when_due: Callable, otherwise: Callable, state):
    """``when_due(state)`` where ``due`` [] (per run) holds, else ``otherwise(state)``: one
    ``lax.cond``, kept a real branch under the run vmap by testing "some run is due" and
    selecting per run inside it (as :func:`foda_jax.train.learning.learn_many` does for warm-up)."""
    if run_axis is None:
        return jax.lax.cond(due, when_due, otherwise, state)

    def per_run(s):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(due, a, b), when_due(s), otherwise(s))
    return jax.lax.cond(wrapper.any_over_runs(due, run_axis), per_run, otherwise, state)
