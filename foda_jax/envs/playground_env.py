"""MuJoCo Playground adapter: the DM Control suite as an :class:`EnvSpec`.

Our names (``"cheetah-run"``) map to Playground's (``"CheetahRun"``) through
:data:`foda_jax.envs.sim_names.DMC_TO_PLAYGROUND`. What Playground 0.2.0 does,
and what this adapter makes of it:

* **done**: every DMC task's ``state.done`` is 1 only when ``qpos`` or
  ``qvel`` became NaN (cartpole adds bounds checks only in its vision
  variant); DMC tasks never terminate otherwise. We treat it as
  ``terminated`` and also terminate on any non-finite observation / reward,
  which are zeroed so NaN never reaches the buffer.
* **episode length**: the config's ``episode_length`` (1000 for every DMC
  task), counted in control steps of ``ctrl_dt``; the shared wrapper applies
  it. With ``action_repeat = k`` the agent-step limit is ``ceil(1000 / k)``.
* **action repeat**: the config carries ``action_repeat=1`` for every DMC
  task, but the env itself ignores it (Playground's training wrapper applies
  it; its PPO preset uses 4 only for PendulumSwingUp). One ``env.step`` is one
  control step (``ctrl_dt``, e.g. 0.01 s for cheetah, 0.025 s for walker,
  i.e. DMC's native control step). This adapter repeats the action
  ``action_repeat`` times (default 1, as in the paper), summing rewards and
  stopping at a termination.
* **impl**: DMC configs default to ``impl="warp"`` (MuJoCo Warp, CUDA only).
  We pass ``impl="jax"`` (MJX's pure-JAX pipeline, runs on CPU and GPU and
  composes with our vmap/auto-reset) unless ``impl`` is given explicitly.
* mujoco-mjx 3.6.0 calls ``jnp.clip(..., a_min=)``, which JAX 0.10 removed
  (fish-swim's fluid model fails to trace); :func:`adapters.patch_clip_kwargs`
  patches just those modules' ``jp`` name.
* actions: every DMC actuator has ctrlrange [-1, 1] (checked at build time;
  another range would be rescaled affinely).
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax.envs.base import EnvSpec
from foda_jax.envs.adapters import (finite_reward_and_done, flat_obs, obs_dim_of, patch_clip_kwargs, traced_once,
                                    strong, strong_like)
from foda_jax.envs.sim_names import DMC_TO_PLAYGROUND


def _registry():
    """Playground's registry module, with a clear error if it is missing."""
    try:
        from mujoco_playground import registry
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("DMC tasks need MuJoCo Playground ('playground' package, "
                          f"pip install -e '.[sim]'): {e}") from e
    return registry


def _load(pg_name: str, impl: Optional[str], overrides: Dict[str, Any]):
    """Load ``pg_name`` with ``impl`` ('jax' default) and the other overrides."""
    registry = _registry()
    cfg = registry.get_default_config(pg_name)
    overrides = dict(overrides)
    if "impl" in cfg:
        overrides["impl"] = impl or "jax"
    elif impl not in (None, "jax"):
        raise ValueError(f"{pg_name} has no 'impl' option; cannot use impl={impl!r}")
    try:
        env = registry.load(pg_name, config_overrides=overrides or None)
    except Exception as e:
        hint = (" MuJoCo Warp needs the warp-lang package and a CUDA GPU; "
                "use impl='jax' instead." if overrides.get("impl") == "warp" else "")
        raise RuntimeError(f"Playground env {pg_name!r} failed to load with overrides "
                           f"{overrides} ({type(e).__name__}: {e}).{hint}") from e
    cfg.update_from_flattened_dict(overrides)
    return env, cfg


def _action_map(env):
    """Map actions in [-1, 1] onto the model's actuator ctrlrange (identity for DMC)."""
    ctrl = np.asarray(env.mj_model.actuator_ctrlrange, np.float32)
    limited = np.asarray(env.mj_model.actuator_ctrllimited, bool)
    if not limited.all() or np.allclose(ctrl, [-1.0, 1.0]):
        return lambda a: a
    low, high = jnp.asarray(ctrl[:, 0]), jnp.asarray(ctrl[:, 1])
    return lambda a: low + (a + 1.0) * 0.5 * (high - low)


def _repeat_step(env, state, action, repeat: int):
    """Step ``repeat`` times with ``action``; sum rewards, freeze after termination.

    Returns (state, reward f32 [], terminated bool []).
    """
    def one(state):
        nxt = strong_like(env.step(state, action), state)
        reward, term = finite_reward_and_done(nxt.reward, nxt.done, nxt.obs)
        return nxt, reward, term

    state, total, term = one(state)
    if repeat == 1:
        return state, total, term

    def body(carry, _):
        st, tot, done = carry
        nxt, r, t = one(st)
        st = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), st, nxt)
        return (st, tot + jnp.where(done, 0.0, r), done | t), None

    (state, total, term), _ = jax.lax.scan(body, (state, total, term), None, length=repeat - 1)
    return state, total, term


def make(name: str, action_repeat: int = 1, impl: Optional[str] = None,
         episode_length: Optional[int] = None,
         config_overrides: Optional[Dict[str, Any]] = None) -> EnvSpec:
    """Build the :class:`EnvSpec` for DMC task ``name`` (e.g. ``"walker-run"``).

    Args:
      name: our DMC name, a key of ``DMC_TO_PLAYGROUND``.
      action_repeat: control steps per agent step (default 1, as in the paper).
      impl: MJX implementation; ``None``/``"jax"`` -> pure JAX, ``"warp"`` ->
        MuJoCo Warp (CUDA only, untested with our wrapper).
      episode_length: time limit in control steps; ``None`` -> the config's
        (1000). The spec's ``episode_length`` is ``ceil(that / action_repeat)``.
      config_overrides: further Playground config overrides.

    Returns:
      EnvSpec with inner state = Playground ``State``; ``reset(key) -> (state,
      obs[obs_dim] f32)``, ``step(state, action) -> (state, obs f32, reward f32
      [], terminated bool [])``.
    """
    if name not in DMC_TO_PLAYGROUND:
        raise ValueError(f"unknown DMC task {name!r}; valid: {', '.join(DMC_TO_PLAYGROUND)}")
    if int(action_repeat) < 1:
        raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
    env, cfg = _load(DMC_TO_PLAYGROUND[name], impl, config_overrides or {})
    patch_clip_kwargs()
    to_ctrl = _action_map(env)
    control_steps = int(episode_length or cfg.episode_length)

    def reset(key):
        state = strong(env.reset(key))
        return state, flat_obs(state.obs)

    def step(state, action):
        ctrl = to_ctrl(jnp.asarray(action, jnp.float32))
        state, reward, terminated = _repeat_step(env, state, ctrl, int(action_repeat))
        return state, flat_obs(state.obs), reward, terminated

    reset, step = traced_once(reset, step)
    return EnvSpec(name=name, obs_dim=obs_dim_of(env.reset), act_dim=int(env.action_size),
                   episode_length=math.ceil(control_steps / int(action_repeat)),
                   reset=reset, step=step, family="playground")
