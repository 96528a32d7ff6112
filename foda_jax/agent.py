"""Static pieces of a run built from a Config: env spec, modules, optimisers.

``build(cfg)`` is called once, outside jit; the returned :class:`Agent` is
closed over by the jitted functions of :mod:`foda_jax.train`.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from foda_jax import envs, networks, sac
from foda_jax.config import Config
from foda_jax.envs.base import EnvSpec


class Agent(NamedTuple):
    """Everything static a run needs: env, network modules, optimisers, losses."""

    cfg: Config
    spec: EnvSpec
    actor: networks.Actor
    critic: networks.Critic
    disc: Optional[networks.PairNet]
    value: Optional[networks.StateNet]
    errnet: Optional[networks.PairNet]
    actor_tx: optax.GradientTransformation
    critic_tx: optax.GradientTransformation
    losses: sac.SACLosses


def env_kwargs(cfg: Config) -> dict:
    """Family-specific keyword arguments for ``envs.make``."""
    from foda_jax.envs import sim_names

    return {"backend": cfg.brax_backend} if cfg.env in sim_names.BRAX else {}


def adam(lr: float, flat: bool) -> optax.GradientTransformation:
    """Adam at ``lr``; ``flat``: over the parameters raveled into one vector.

    Adam is elementwise, so raveling changes only float rounding (XLA fuses
    the two programs differently; tests/test_sac.py checks one update agrees
    to 1e-7); it turns one small update per parameter leaf into one update
    per network: fewer kernels (``experiments.kernel_count`` counts them;
    ``experiments.bench``'s ``flat-adam`` rows time them).
    """
    tx = optax.adam(lr)
    return optax.flatten(tx) if flat else tx


def default_flat_adam() -> bool:
    """Flat Adam's default: on where JAX's default backend is a GPU (fewer kernels pay there),
    off elsewhere (slower on a CPU)."""
    return jax.default_backend() == "gpu"


def default_concurrent_kernels() -> bool:
    """Concurrent command buffers' default (``Config.concurrent_kernels``): on where JAX's default
    backend is a GPU (an update's small independent kernels overlap: docs/performance.md), off
    elsewhere (the option only concerns GPU programs)."""
    return jax.default_backend() == "gpu"


def default_group_runs() -> bool:
    """Run groups' default (``Config.group_runs``): on where JAX's default backend is the CPU
    (a SAC run skips the discriminator's and the value net's FLOPs: docs/performance.md), off
    elsewhere (on a GPU, bound by kernel count, the 20-run learner ran 0.99x grouped)."""
    return jax.default_backend() == "cpu"


BACKEND_FIELDS = {"flat_adam": default_flat_adam, "concurrent_kernels": default_concurrent_kernels, "group_runs": default_group_runs}

# the XLA option Config.concurrent_kernels sets, and its value
SCHEDULING_OPTION = ("xla_gpu_command_buffer_scheduling_mode", "CONCURRENT")


def compiler_options(cfg: Config) -> Optional[dict]:
    """The XLA compile options of ``cfg``'s programs (``jax.jit(..., compiler_options=...)``):
    the concurrent command-buffer mode if ``cfg.concurrent_kernels``, else None (XLA's default)."""
    return dict([SCHEDULING_OPTION]) if cfg.concurrent_kernels else None


def resolve_config(cfg: Config, like: Optional[Config] = None) -> Config:
    """``cfg`` with the fields left to the backend (None in :data:`BACKEND_FIELDS`) decided:
    as in ``like`` (a resumed run keeps its saved value) or, without ``like``, by the
    backend's default."""
    decided = {}
    for name, default in BACKEND_FIELDS.items():
        if getattr(cfg, name) is None:
            saved = getattr(like, name) if like is not None else None
            decided[name] = saved if saved is not None else default()
    return dataclasses.replace(cfg, **decided) if decided else cfg


def build(cfg: Config, env_spec: Optional[EnvSpec] = None) -> Agent:
    """Validate ``cfg`` (resolved by :func:`resolve_config`) and build the static agent
    (its env spec made if not given)."""
    cfg = resolve_config(cfg).validate()
    spec = env_spec if env_spec is not None else envs.make(cfg.env, **env_kwargs(cfg))
    learners = cfg.active_learners
    dt = jnp.dtype(cfg.matmul_dtype)
    actor = networks.Actor(cfg.hidden, spec.act_dim, dtype=dt)
    critic = networks.Critic(cfg.hidden, dtype=dt)
    return Agent(
        cfg=cfg,
        spec=spec,
        actor=actor,
        critic=critic,
        disc=networks.PairNet(cfg.hidden, dtype=dt) if "disc" in learners else None,
        value=networks.StateNet(cfg.hidden, dtype=dt) if "value" in learners else None,
        errnet=networks.PairNet(cfg.hidden, nonneg=True, dtype=dt) if "errnet" in learners else None,
        actor_tx=adam(cfg.actor_lr, cfg.flat_adam),
        critic_tx=adam(cfg.critic_lr, cfg.flat_adam),
        losses=sac.make_losses(actor, critic, spec.act_dim),
    )
