"""The shared wrapper: auto-reset, time limits and episode bookkeeping.

It turns an :class:`~foda_jax.envs.base.EnvSpec` into ``reset``/``step`` over
an :class:`EnvState` that carries what FoDA stores with each transition:

* ``t``     -- index of the *next* transition inside its episode (0 at reset);
* ``ret``   -- undiscounted return of the episode so far, C (reset to 0);
* ``s0``    -- the episode's first observation;
* ``key``   -- a PRNG key, split at every reset, so each episode starts from a
  fresh random state (unlike Brax's AutoResetWrapper, which replays one).

``step`` returns the new state and a :class:`Transition` whose ``next_obs`` is
the true final observation even when the environment was reset, and whose
``terminated`` / ``truncated`` flags are kept apart (a time-limit cut is
``truncated`` and still bootstraps).
"""
from __future__ import annotations

from typing import Any, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from foda_jax.envs.base import EnvSpec

Array = jax.Array


@struct.dataclass
class EnvState:
    """State of one wrapped environment (vmap adds a leading env axis)."""

    inner: Any
    obs: Array  # [obs_dim] current observation s_t
    t: Array  # int32 [] index of the next transition in the episode
    ret: Array  # float32 [] return so far, sum of rewards before s_t
    s0: Array  # [obs_dim] first observation of the episode
    key: Array  # PRNG key for future resets
    episodes: Array  # int32 [] number of episodes finished by this env


@struct.dataclass
class Transition:
    """One stored transition; every field has the env axis leading when batched.

    ``ret`` is C_t = sum_{j<=t} r_j, including this step's reward; ``t`` is the
    step index of (obs, action) inside the episode, starting at 0.
    """

    obs: Array
    action: Array
    reward: Array
    next_obs: Array
    terminated: Array
    truncated: Array
    t: Array
    ret: Array
    s0: Array


def reset(spec: EnvSpec, key: Array) -> EnvState:
    """Reset one wrapped env: key -> EnvState with t=0, C=0, s0=obs."""
    key, sub = jax.random.split(key)
    inner, obs = spec.reset(sub)
    obs = jnp.asarray(obs, jnp.float32)
    return EnvState(
        inner=inner,
        obs=obs,
        t=jnp.zeros((), jnp.int32),
        ret=jnp.zeros((), jnp.float32),
        s0=obs,
        key=key,
        episodes=jnp.zeros((), jnp.int32),
    )


def step(spec: EnvSpec, state: EnvState, action: Array) -> Tuple[EnvState, Transition]:
    """Step one wrapped env with ``action`` [act_dim]; auto-resets when done.

    Returns the state to act from next (the reset state if the episode ended)
    and the transition just made (with the true final next_obs).
    """
    action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    inner, next_obs, reward, terminated = spec.step(state.inner, action)
    next_obs = jnp.asarray(next_obs, jnp.float32)
    reward = jnp.asarray(reward, jnp.float32)
    terminated = jnp.asarray(terminated, jnp.bool_)
    truncated = jnp.logical_and(~terminated, state.t + 1 >= spec.episode_length)
    ret = state.ret + reward
    trans = Transition(
        obs=state.obs, action=action, reward=reward, next_obs=next_obs,
        terminated=terminated, truncated=truncated, t=state.t, ret=ret, s0=state.s0,
    )
    done = terminated | truncated
    running = state.replace(inner=inner, obs=next_obs, t=state.t + 1, ret=ret)
    fresh = reset(spec, state.key).replace(episodes=state.episodes + 1)
    new_state = jax.tree_util.tree_map(
        lambda a, b: jnp.where(done, a, b), fresh, running
    )
    return new_state, trans


def batch_reset(spec: EnvSpec, key: Array, num_envs: int) -> EnvState:
    """Reset ``num_envs`` independent envs (each with its own key)."""
    return jax.vmap(lambda k: reset(spec, k))(jax.random.split(key, num_envs))


def batch_step(spec: EnvSpec, state: EnvState, action: Array) -> Tuple[EnvState, Transition]:
    """Vectorised :func:`step`: state and action [num_envs, ...]."""
    return jax.vmap(lambda s, a: step(spec, s, a))(state, action)
