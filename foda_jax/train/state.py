"""A run's state (:class:`TrainState`): its learners, replay buffer, envs, key and counters.

:func:`init_state` builds a fresh one; :data:`LEARNER_FIELDS` and
:func:`learners_of` name the learners a diverged run keeps frozen.
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from foda_jax import replay, sac
from foda_jax.agent import Agent
from foda_jax.config import Hyper
from foda_jax.envs import wrapper
from foda_jax.envs.wrapper import EnvState, example_transition

Array = jax.Array


# Bits of TrainState.nonfinite, in this order (the runner names them).
LOSS_NAMES = ("critic_loss", "actor_loss", "alpha_loss", "weights", "disc_loss", "v_loss", "err_loss")


@struct.dataclass
class TrainState:
    """All state of one run. Optional learners are None when not compiled in."""

    actor: sac.Learner
    critic: sac.Learner
    log_alpha: sac.Learner
    disc: Optional[sac.Learner]
    value: Optional[sac.Learner]
    errnet: Optional[sac.Learner]
    actor_old: Optional[Any]  # foda-lr: pi_old, the actor params of the last snapshot; None if not compiled in
    remern_temp: Array  # float32 [] running mean of the error net's output
    replay: replay.ReplayState
    env: Optional[EnvState]
    key: Array
    step: Array  # int32 [] scan iterations done (env steps per env)
    nonfinite: Array  # int32 [] bitmask over LOSS_NAMES, sticky
    diverged_at: Array  # int32 [] env step at which the run diverged (its learners frozen since); -1: never
    hyper: Hyper


def _aux_learner(agent: Agent, net, key: Array, *inputs, target: bool) -> Optional[sac.Learner]:
    """A Learner for optional network ``net`` (None when not compiled in)."""
    if net is None:
        return None
    return sac.make_learner(net.init(key, *inputs), agent.critic_tx, target)


def init_state(agent: Agent, key: Array, hyper: Hyper) -> TrainState:
    """Fresh TrainState: networks, optimisers, empty buffer, reset envs."""
    cfg, spec = agent.cfg, agent.spec
    keys = jax.random.split(key, 7)
    obs = jnp.zeros((1, spec.obs_dim), jnp.float32)
    act = jnp.zeros((1, spec.act_dim), jnp.float32)
    env_state = None if spec.family == "host" else wrapper.batch_reset(spec, keys[5], cfg.num_envs)
    actor = sac.make_learner(agent.actor.init(keys[0], obs), agent.actor_tx, False)
    return TrainState(
        actor=actor,
        critic=sac.make_learner(agent.critic.init(keys[1], obs, act), agent.critic_tx, True),
        log_alpha=sac.make_learner(jnp.zeros((), jnp.float32), agent.actor_tx, False),
        disc=_aux_learner(agent, agent.disc, keys[2], obs, act, target=False),
        value=_aux_learner(agent, agent.value, keys[3], obs, target=True),
        errnet=_aux_learner(agent, agent.errnet, keys[4], obs, act, target=True),
        actor_old=actor.params if "logratio" in cfg.active_learners else None,
        remern_temp=jnp.asarray(10.0, jnp.float32),
        replay=replay.init(example_transition(spec), cfg.buffer_size, "logratio" in cfg.active_learners),
        env=env_state,
        key=keys[6],
        step=jnp.zeros((), jnp.int32),
        nonfinite=jnp.zeros((), jnp.int32),
        diverged_at=jnp.full((), -1, jnp.int32),
        hyper=hyper,
    )


# The TrainState fields of a run's learners: what a diverged run keeps at its last finite values
# (parameters, Polyak targets, optimiser states, ReMERN's running temperature). Its env, buffer
# (transitions, PER priorities, foda-lr's L and pi_old snapshot), key and counters go on.
LEARNER_FIELDS = ("actor", "critic", "log_alpha", "disc", "value", "errnet", "remern_temp")


def learners_of(state: TrainState) -> Tuple:
    """The :data:`LEARNER_FIELDS` of ``state``, in that order (None where not compiled in)."""
    return tuple(getattr(state, f) for f in LEARNER_FIELDS)


def all_finite(tree) -> Array:
    """bool []: every element of every floating-point leaf of ``tree`` is finite (True if none)."""
    ok = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(ok)) if ok else jnp.asarray(True)
