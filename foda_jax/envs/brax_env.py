"""Brax adapter: Brax's raw environments as an :class:`EnvSpec` (family "brax").

The raw env is used -- no EpisodeWrapper, no AutoResetWrapper -- because time
limits, auto-reset and the t / C_t / s0 bookkeeping live in
:mod:`foda_jax.envs.wrapper`. What this adapter reports:

* ``terminated`` = the raw env's ``state.done`` (a true termination, e.g. the
  humanoid falling with ``terminate_when_unhealthy``), OR'ed with a guard for
  a non-finite observation (a diverged simulation); non-finite obs / reward
  entries are replaced by 0 so a blow-up can never put NaN into the buffer.
* actions in [-1, 1]: Brax's humanoid, humanoidstandup, inverted_pendulum and
  pusher map [-1, 1] to their actuator ranges themselves; every other Brax env
  has ctrlrange [-1, 1]. Should an env not in the first set have another
  range, the adapter rescales [-1, 1] affinely onto it.
* no action repeat (Brax's ``n_frames`` physics substeps stay as Brax sets
  them); ``episode_length`` defaults to 1000.

The helpers shared with the Playground adapter live in
:mod:`foda_jax.envs.adapters`; this module imports Brax only inside
:func:`make`.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from foda_jax.envs.adapters import (finite_reward_and_done, flat_obs, obs_dim_of, patch_clip_kwargs, traced_once,
                                    strong, strong_like)
from foda_jax.envs.base import EnvSpec

BACKENDS = ("mjx", "generalized", "positional", "spring")

# Brax envs whose step() already maps actions in [-1, 1] onto their ctrlrange.
_RESCALE_INSIDE_BRAX = frozenset({"humanoid", "humanoidstandup", "inverted_pendulum", "pusher"})


def _construct(name: str, backend: str, **env_kwargs):
    """Instantiate Brax's raw env ``name`` on ``backend`` with a clear error."""
    try:
        from brax import envs as brax_envs
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError(f"Brax env {name!r} needs the 'brax' package "
                          f"(pip install -e '.[sim]'): {e}") from e
    if backend not in BACKENDS:
        raise ValueError(f"unknown Brax backend {backend!r}; choose one of {BACKENDS}")
    try:
        return brax_envs.get_environment(name, backend=backend, **env_kwargs)
    except KeyError as e:
        raise ValueError(f"Brax has no env {name!r}") from e
    except Exception as e:  # backend missing / unsupported for this env
        raise RuntimeError(f"Brax env {name!r} could not be built with backend {backend!r} "
                           f"({type(e).__name__}: {e}); try backend='mjx' or "
                           f"another of {BACKENDS}") from e


def _action_map(name: str, env):
    """Function mapping our actions in [-1, 1] to what ``env.step`` expects."""
    ctrl = getattr(getattr(env.sys, "actuator", None), "ctrl_range", None)
    if name in _RESCALE_INSIDE_BRAX or ctrl is None:
        return lambda a: a
    ctrl = np.asarray(ctrl, np.float32)
    if ctrl.shape[0] != env.action_size or np.allclose(ctrl, [-1.0, 1.0]):
        return lambda a: a
    low, high = jnp.asarray(ctrl[:, 0]), jnp.asarray(ctrl[:, 1])
    return lambda a: low + (a + 1.0) * 0.5 * (high - low)


def make(name: str, backend: str = "mjx", episode_length: int = 1000, **env_kwargs) -> EnvSpec:
    """Build the :class:`EnvSpec` for Brax env ``name`` (e.g. ``"humanoid"``).

    Args:
      name: Brax registry name (see ``foda_jax.envs.sim_names.BRAX``).
      backend: physics pipeline, one of :data:`BACKENDS` (default ``"mjx"``).
      episode_length: time limit applied by the shared wrapper (default 1000).
      **env_kwargs: passed to the Brax env constructor (e.g.
        ``terminate_when_unhealthy=False``).

    Returns:
      EnvSpec with inner state = Brax ``State``; ``reset(key) -> (state,
      obs[obs_dim] f32)``, ``step(state, action[act_dim]) -> (state, obs f32,
      reward f32 [], terminated bool [])``.
    """
    env = _construct(name, backend, **env_kwargs)
    patch_clip_kwargs()
    to_ctrl = _action_map(name, env)

    def reset(key):
        state = strong(env.reset(key))
        return state, flat_obs(state.obs)

    def step(state, action):
        nxt = env.step(state, to_ctrl(jnp.asarray(action, jnp.float32)))
        nxt = strong_like(nxt, state)
        reward, terminated = finite_reward_and_done(nxt.reward, nxt.done, nxt.obs)
        return nxt, flat_obs(nxt.obs), reward, terminated

    reset, step = traced_once(reset, step)
    return EnvSpec(name=name, obs_dim=obs_dim_of(env.reset), act_dim=int(env.action_size),
                   episode_length=int(episode_length), reset=reset, step=step, family="brax")
