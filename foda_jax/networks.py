"""Flax modules: actor, critic ensemble, value net, discriminator, error net.

All are MLPs over flat float32 inputs. The twin critics are one ``Critic``
module: one network whose parameters carry a leading member axis
(``nn.vmap``), the same on every backend.

``dtype`` (every module) is the dtype the dense layers compute in:
float32 (the default), or bfloat16 for bf16 matmuls (``Config.matmul_dtype``).
Parameters stay float32 either way, and every module's outputs are float32,
so the losses, targets and optimiser states never see bf16.
"""
from __future__ import annotations

from typing import Any, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class MLP(nn.Module):
    """ReLU MLP: [..., in] -> [..., out] float32 (layers computed in ``dtype``)."""

    hidden: Sequence[int]
    out: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        sizes = (*self.hidden, self.out)
        for i, h in enumerate(sizes):
            x = nn.Dense(h, dtype=self.dtype)(x)  # named Dense_i
            if i < len(self.hidden):
                x = nn.relu(x)
        return x.astype(jnp.float32)


class Actor(nn.Module):
    """Tanh-Gaussian policy head: obs [..., obs] -> (mean, log_std) [..., act]."""

    hidden: Sequence[int]
    act_dim: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs) -> Tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.act_dim, self.dtype)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class QNet(nn.Module):
    """One critic: (obs, act) -> Q [...]."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs, act):
        return MLP(self.hidden, 1, self.dtype)(jnp.concatenate([obs, act], -1))[..., 0]


class Critic(nn.Module):
    """Ensemble of ``n`` critics: (obs, act) -> Q [n, ...].

    One module whose parameters carry a leading member axis
    (``VmapQNet_0``), so each layer is one batched matmul.
    """

    hidden: Sequence[int]
    n: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs, act):
        ens = nn.vmap(
            QNet, variable_axes={"params": 0}, split_rngs={"params": True},
            in_axes=None, out_axes=0, axis_size=self.n,
        )
        return ens(self.hidden, self.dtype)(obs, act)


class StateNet(nn.Module):
    """Scalar function of the state, V(s) -> [...] (FoDA's value net)."""

    hidden: Sequence[int]
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1, self.dtype)(obs)[..., 0]


class PairNet(nn.Module):
    """Scalar function of (s, a) -> [...]: LFIW discriminator logit, error net."""

    hidden: Sequence[int]
    nonneg: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs, act):
        y = MLP(self.hidden, 1, self.dtype)(jnp.concatenate([obs, act], -1))[..., 0]
        return nn.softplus(y) if self.nonneg else y


def sample_action(mean, log_std, key):
    """Reparameterised tanh-Gaussian sample and its log-prob.

    mean, log_std: [..., act]. Returns (action in (-1,1) [..., act], log_pi [...]),
    with the tanh change of variables log(1 - tanh(u)^2) in its stable form.
    """
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape, mean.dtype)
    logp_u = -0.5 * (((u - mean) / std) ** 2 + 2 * log_std + jnp.log(2 * jnp.pi))
    log_det = 2.0 * (jnp.log(2.0) - u - nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(logp_u - log_det, axis=-1)


ATANH_EPS = 1e-6  # stored actions are clipped to [-1 + eps, 1 - eps] before atanh


def action_log_prob(mean, log_std, action):
    """log pi(a|s) of a GIVEN action under the tanh-Gaussian head (the inverse of :func:`sample_action`).

    mean, log_std, action: [..., act], action in [-1, 1] (a stored one:
    clipped to [-1 + ATANH_EPS, 1 - ATANH_EPS] first, as tanh of a float32
    sample can round to +-1). u = atanh(a); returns log pi [...] =
    sum_k [log N(u_k; mean_k, std_k) - log(1 - tanh(u_k)^2)], the same
    density :func:`sample_action` reports for its own samples.
    """
    a = jnp.clip(action, -1.0 + ATANH_EPS, 1.0 - ATANH_EPS)
    u = jnp.arctanh(a)
    logp_u = -0.5 * (((u - mean) / jnp.exp(log_std)) ** 2 + 2 * log_std + jnp.log(2 * jnp.pi))
    log_det = 2.0 * (jnp.log(2.0) - u - nn.softplus(-2.0 * u))
    return jnp.sum(logp_u - log_det, axis=-1)
