"""Static pieces of a run built from a Config and a Layout: env spec, modules, optimisers.

``build(cfg, layout=...)`` is called once, outside jit; the returned :class:`Agent` is
closed over by the jitted functions of :mod:`foda_jax.train`.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp
import optax

from foda_jax import envs, networks, sac
from foda_jax import layout as layout_mod
from foda_jax.config import Config
from foda_jax.envs.base import EnvSpec
from foda_jax.layout import Layout


class Agent(NamedTuple):
    """Everything static a run needs: env, network modules, optimisers, losses, and the
    resolved :class:`foda_jax.layout.Layout` its programs compile with."""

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
    layout: Layout = Layout()


def env_kwargs(cfg: Config) -> dict:
    """Family-specific keyword arguments for ``envs.make``."""
    from foda_jax.envs import sim_names

    return {"backend": cfg.brax_backend} if cfg.env in sim_names.BRAX else {}


def adam(lr: float, flat: bool) -> optax.GradientTransformation:
    """Adam at ``lr``; ``flat``: over the parameters raveled into one vector.

    Adam is elementwise, so raveling changes only float rounding (XLA fuses
    the two programs differently; tests/test_sac.py checks one update agrees
    to 1e-7); it turns one small update per parameter leaf into one update
    per network: fewer kernels (``experiments.diagnostics.kernel_count`` counts them;
    ``experiments.bench``'s ``flat-adam`` rows time them).
    """
    tx = optax.adam(lr)
    return optax.flatten(tx) if flat else tx


def compiler_options(layout: Layout) -> Optional[dict]:
    """The XLA compile options of programs laid out as ``layout`` (:func:`foda_jax.layout.compiler_options`)."""
    return layout_mod.compiler_options(layout)


def build(cfg: Config, env_spec: Optional[EnvSpec] = None, layout: Optional[Layout] = None) -> Agent:
    """Validate ``cfg`` and build the static agent (its env spec made if not given), compiled as
    ``layout`` (default ``Layout()``; its None fields decided by :func:`foda_jax.layout.resolve`)."""
    cfg = cfg.validate()
    layout = layout_mod.resolve(layout)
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
        actor_tx=adam(cfg.actor_lr, layout.flat_adam),
        critic_tx=adam(cfg.critic_lr, layout.flat_adam),
        losses=sac.make_losses(actor, critic, spec.act_dim),
        layout=layout,
    )
