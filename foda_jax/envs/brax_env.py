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

The helpers :func:`strong_like`, :func:`strong`, :func:`flat_obs` and
:func:`patch_clip_kwargs` are shared with the Playground adapter; this module
imports Brax only inside :func:`make`.
"""
from __future__ import annotations

import importlib
import inspect
import types
from typing import Any, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax.envs.base import EnvSpec

BACKENDS = ("mjx", "generalized", "positional", "spring")

# Brax envs whose step() already maps actions in [-1, 1] onto their ctrlrange.
_RESCALE_INSIDE_BRAX = frozenset({"humanoid", "humanoidstandup", "inverted_pendulum", "pusher"})


# Modules of mujoco-mjx 3.6.0 / brax 0.14.2 that call jnp.clip(x, a_min=...),
# keywords JAX >= 0.10 no longer accepts (fish-swim's fluid model hits it).
_CLIP_KWARG_MODULES = ("mujoco.mjx._src.passive", "mujoco.mjx._src.collision_driver",
                       "mujoco.mjx._src.forward", "brax.fluid")


class _ClipCompatNumpy(types.ModuleType):
    """``jax.numpy`` whose ``clip`` also takes the old ``a_min`` / ``a_max`` keywords."""

    def __getattr__(self, attr):
        return getattr(jnp, attr)

    @staticmethod
    def clip(x, min=None, max=None, *, a_min=None, a_max=None):  # noqa: A002
        """``jnp.clip`` accepting either ``min``/``max`` or ``a_min``/``a_max``."""
        return jnp.clip(x, a_min if min is None else min, a_max if max is None else max)


def patch_clip_kwargs() -> None:
    """Let the simulator modules' ``jp.clip(..., a_min=)`` calls run on new JAX.

    Replaces the ``jp`` (= ``jax.numpy``) global of just the modules in
    ``_CLIP_KWARG_MODULES`` by a proxy whose ``clip`` maps ``a_min``/``a_max``
    to ``min``/``max``. A no-op when ``jnp.clip`` still takes ``a_min`` or a
    module is absent; idempotent.
    """
    try:
        if "a_min" in inspect.signature(jnp.clip).parameters:
            return
    except (TypeError, ValueError):  # signature unavailable: patching is harmless
        pass
    for mod_name in _CLIP_KWARG_MODULES:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            continue
        if getattr(mod, "jp", None) is jnp:
            mod.jp = _ClipCompatNumpy("jax.numpy")


def _dtype(x: Any):
    """dtype of an array leaf (Python scalars -> their JAX default dtype)."""
    return x.dtype if hasattr(x, "dtype") else jnp.asarray(x).dtype


def _cast(x: Any, dtype) -> jax.Array:
    """``x`` as a strongly typed array of ``dtype`` (PRNG-key arrays untouched)."""
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return x
    return jax.lax.convert_element_type(jnp.asarray(x), dtype)


def strong(tree: Any) -> Any:
    """Drop JAX weak types from every leaf of ``tree``, keeping its dtypes.

    A leaf that is weakly typed on reset but strongly typed after a step (or
    the reverse) makes a jitted step recompile and a scan carry mismatch.
    """
    return jax.tree_util.tree_map(lambda x: _cast(x, _dtype(x)), tree)


def strong_like(tree: Any, like: Any) -> Any:
    """Cast every leaf of ``tree`` to the dtype of the matching leaf in ``like``.

    Both pytrees must have the same structure (the env state before and after
    a step); the result is strongly typed, so its avals equal ``like``'s.
    """
    return jax.tree_util.tree_map(lambda x, y: _cast(x, _dtype(y)), tree, like)


def flat_obs(obs: Any) -> jax.Array:
    """Flatten an observation (array or dict of arrays) to float32 [obs_dim].

    Dict entries are concatenated in sorted-key order (pytree order).
    Non-finite entries are replaced by 0.
    """
    leaves = [jnp.ravel(jnp.asarray(x, jnp.float32)) for x in jax.tree_util.tree_leaves(obs)]
    flat = leaves[0] if len(leaves) == 1 else jnp.concatenate(leaves)
    return jnp.where(jnp.isfinite(flat), flat, 0.0)


def finite_reward_and_done(reward: Any, done: Any, obs: Any) -> Tuple[jax.Array, jax.Array]:
    """float32 reward [] (non-finite -> 0) and bool terminated [].

    ``terminated`` is ``done > 0.5`` OR any non-finite observation entry.
    """
    reward = jnp.asarray(reward, jnp.float32)
    bad_obs = jnp.any(jnp.stack([~jnp.all(jnp.isfinite(jnp.asarray(x)))
                                 for x in jax.tree_util.tree_leaves(obs)]))
    terminated = (jnp.asarray(done, jnp.float32) > 0.5) | bad_obs | ~jnp.isfinite(reward)
    return jnp.where(jnp.isfinite(reward), reward, 0.0), terminated


def obs_dim_of(reset_fn) -> int:
    """Length of the flat observation produced by ``reset_fn(key).obs`` (traced only)."""
    abstract_key = jax.ShapeDtypeStruct((2,), jnp.uint32)  # a raw PRNG key, shape only
    shapes = jax.eval_shape(reset_fn, abstract_key).obs
    return int(sum(int(np.prod(s.shape)) for s in jax.tree_util.tree_leaves(shapes)))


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

    return EnvSpec(name=name, obs_dim=obs_dim_of(env.reset), act_dim=int(env.action_size),
                   episode_length=int(episode_length), reset=reset, step=step, family="brax")
