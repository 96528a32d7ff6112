"""Helpers shared by the simulator adapters (Brax, MuJoCo Playground).

Strong typing of env-state leaves (:func:`strong`, :func:`strong_like`), the
flat float32 observation (:func:`flat_obs`, :func:`obs_dim_of`), the
non-finite guard on reward and termination (:func:`finite_reward_and_done`),
the jitted reset/step pair every program traces once (:func:`traced_once`)
and the ``jnp.clip`` keyword shim for the simulators' modules
(:func:`patch_clip_kwargs`). Imports no simulator.
"""
from __future__ import annotations

import importlib
import inspect
import types
from typing import Any, Tuple

import jax
import jax.numpy as jnp
import numpy as np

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


def traced_once(reset_fn, step_fn):
    """``(jax.jit(reset_fn), jax.jit(step_fn))``: the same functions, traced once per input shapes.

    A simulator's step and reset are most of a training chunk's trace.
    Inside another ``jit`` (and under ``vmap``) a jitted function's traced
    program is cached, so the warm-up chunk, the learning chunk and the
    evaluation reuse it instead of tracing the simulator again (a 25-run
    cheetah-run learning chunk: 17.5 s of trace and lowering down to 3.7 s
    on the 2-core CPU, docs/performance.md); XLA inlines the call, so the
    compiled programs compute the same.
    """
    return jax.jit(reset_fn), jax.jit(step_fn)
