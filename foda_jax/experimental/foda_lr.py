"""foda-lr's schedule: the pi_old snapshot and the refresh of the buffer's prefix log-ratio L.

The refresh itself (segments, truncation, blocks) is
:mod:`foda_jax.experimental.logratio`'s; here are its inputs from the state
and the iterations on which it is due. ``state`` is a
:class:`foda_jax.train.state.TrainState`, used by its fields only: this
module does not import :mod:`foda_jax.train`, whose chunk imports it.
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import jax

from foda_jax.agent import Agent
from foda_jax.branches import branch_per_run
from foda_jax.experimental import logratio

Array = jax.Array


def refresh_log_ratio(agent: Agent, state: Any) -> Tuple[Array, Any]:
    """foda-lr's refresh: (every slot's prefix log-ratio L [capacity] between the actor
    snapshot ``actor_old`` and the current actor, the new snapshot = current actor params).

    See :mod:`foda_jax.experimental.logratio` (segments, truncation, blocks).
    """
    cfg = agent.cfg
    buf = logratio.refresh(agent.actor, state.actor.params, state.actor_old, state.replay,
                           cfg.num_envs, cfg.lr_block)
    return buf.log_ratio, state.actor.params


def maybe_refresh(agent: Agent, state: Any, run_axis: Optional[str] = None,
                  phase: str = "any") -> Any:
    """foda-lr's schedule: snapshot pi_old, and refresh the buffer's L, on the due iterations.

    With R = ``cfg.lr_refresh_iters`` and G = ``cfg.lr_gap_iters`` (G <= R):
    the actor is snapshotted (``actor_old``) at iterations with
    ``(step + G) % R == 0`` and the buffer refreshed (:func:`refresh_log_ratio`,
    which also snapshots) at ``step % R == 0`` once warm-up is over, so each
    refresh measures the policy's change over the last G iterations (all of
    them if G = R). Every run of a program shares the step counter, so the
    same iterations are due in every run. ``run_axis`` / ``phase`` as in
    :func:`foda_jax.train.learning.learn_many` (real branches under the run vmap, none in "warmup",
    where the actor does not change).
    """
    cfg = agent.cfg
    if "logratio" not in cfg.active_learners or phase == "warmup":
        return state
    refresh_due = state.step % cfg.lr_refresh_iters == 0
    if phase != "learning":
        refresh_due = refresh_due & (state.step * cfg.num_envs >= cfg.warmup_steps)
    snap_due = (state.step + cfg.lr_gap_iters) % cfg.lr_refresh_iters == 0

    def fields(s):
        return s.replay.log_ratio, s.actor_old
    log_ratio, actor_old = branch_per_run(refresh_due, run_axis, lambda s: refresh_log_ratio(agent, s), fields,
                                          state)
    if cfg.lr_gap_iters < cfg.lr_refresh_iters:  # else the refresh's own snapshot is the one
        actor_old = branch_per_run(snap_due, run_axis, lambda s: s.actor.params, lambda s: s.actor_old,
                                   state.replace(actor_old=actor_old))
    return state.replace(replay=state.replay.replace(log_ratio=log_ratio), actor_old=actor_old)
