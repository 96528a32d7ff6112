"""Static pieces of a run built from a Config: env spec, modules, optimisers.

``build(cfg)`` is called once, outside jit; the returned :class:`Agent` is
closed over by the jitted functions of :mod:`foda_jax.train`.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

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
    per network: fewer kernels (2-core CPU, jax 0.10.2, ``Config(method='foda')``:
    343 instead of 380 ``fusion(`` instructions in the compiled learn step;
    the GPU effect is what ``experiments.bench``'s ``flat-adam`` row measures).
    """
    tx = optax.adam(lr)
    return optax.flatten(tx) if flat else tx


def build(cfg: Config, spec: Optional[EnvSpec] = None) -> Agent:
    """Validate ``cfg`` and build the static agent (env spec made if not given)."""
    cfg.validate()
    spec = spec if spec is not None else envs.make(cfg.env, **env_kwargs(cfg))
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
