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
``truncated`` and still bootstraps). ``advance`` is the same step without the
reset (evaluation uses it: each env plays exactly one episode).

``batch_step`` (many envs) computes the resets only on steps where some
episode ended, behind a ``lax.cond``: a Playground DM Control reset settles
the model for many physics steps (cheetah-run: 200), so resetting every env
at every step and selecting with ``where`` would make stepping far slower
(docs/performance.md).
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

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


# The dtype every Transition field is stored with (the replay buffer, the host loop's arrays).
TRANSITION_DTYPES = dict(obs=jnp.float32, action=jnp.float32, reward=jnp.float32, next_obs=jnp.float32,
                         terminated=jnp.bool_, truncated=jnp.bool_, t=jnp.int32, ret=jnp.float32,
                         s0=jnp.float32)


def example_transition(env_spec: EnvSpec) -> Transition:
    """A zero transition of one env with the stored dtypes and shapes (obs [obs_dim], action [act_dim])."""
    shapes = dict(obs=(env_spec.obs_dim,), action=(env_spec.act_dim,), next_obs=(env_spec.obs_dim,),
                  s0=(env_spec.obs_dim,))
    return Transition(**{f: jnp.zeros(shapes.get(f, ()), dt) for f, dt in TRANSITION_DTYPES.items()})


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


def advance(spec: EnvSpec, state: EnvState, action: Array) -> Tuple[EnvState, Transition]:
    """Step one wrapped env with ``action`` [act_dim], without resetting.

    Returns the state after the step (t+1, C updated; still the old episode
    even when it just ended) and the transition just made.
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
    return state.replace(inner=inner, obs=next_obs, t=state.t + 1, ret=ret), trans


def _fresh(spec: EnvSpec, state: EnvState) -> EnvState:
    """The next episode's first state of one env (from its own key; episodes + 1)."""
    return reset(spec, state.key).replace(episodes=state.episodes + 1)


def _select(done: Array, fresh: EnvState, running: EnvState) -> EnvState:
    """Per env: ``fresh`` where ``done`` [] else ``running``."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), fresh, running)


def step(spec: EnvSpec, state: EnvState, action: Array) -> Tuple[EnvState, Transition]:
    """Step one wrapped env with ``action`` [act_dim]; auto-resets when done.

    Returns the state to act from next (the reset state if the episode ended)
    and the transition just made (with the true final next_obs).
    """
    running, trans = advance(spec, state, action)
    return _select(trans.terminated | trans.truncated, _fresh(spec, state), running), trans


def batch_reset(spec: EnvSpec, key: Array, num_envs: int) -> EnvState:
    """Reset ``num_envs`` independent envs (each with its own key)."""
    return jax.vmap(lambda k: reset(spec, k))(jax.random.split(key, num_envs))


def batch_advance(spec: EnvSpec, state: EnvState, action: Array) -> Tuple[EnvState, Transition]:
    """Vectorised :func:`advance` (no resets): state and action [num_envs, ...]."""
    return jax.vmap(lambda s, a: advance(spec, s, a))(state, action)


def any_over_runs(pred: Array, run_axis: Optional[str]) -> Array:
    """``any(pred)`` [] over this run's values and, with ``run_axis`` (the
    ``axis_name`` of an enclosing vmap over runs), over every run: unbatched
    under that vmap, so a ``lax.cond`` on it stays a real branch."""
    pred = jnp.any(pred)
    if run_axis is None:
        return pred
    return jax.lax.psum(pred.astype(jnp.int32), run_axis) > 0


def batch_step(spec: EnvSpec, state: EnvState, action: Array,
               run_axis: Optional[str] = None) -> Tuple[EnvState, Transition]:
    """Vectorised :func:`step`: state and action [num_envs, ...]; auto-resets.

    The same result as ``vmap(step)``, but the resets (for some simulators far
    dearer than a step: Playground's DM Control tasks settle the model for
    many physics steps in ``reset``) are computed only when some env's
    episode ended, behind a ``lax.cond``. Under ``jax.vmap`` over runs a
    per-run predicate would turn that cond into a select that computes both
    sides; pass the vmap's ``axis_name`` as ``run_axis`` and the predicate
    becomes "some env of some run is done" (a ``psum`` over the vmapped axis),
    which stays a real branch.
    """
    running, trans = batch_advance(spec, state, action)
    done = trans.terminated | trans.truncated

    def with_resets(running):
        return jax.vmap(_select)(done, jax.vmap(lambda s: _fresh(spec, s))(state), running)

    return jax.lax.cond(any_over_runs(done, run_axis), with_resets, lambda r: r, running), trans
