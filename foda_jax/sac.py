"""SAC (Haarnoja et al. 2018) losses and the one gradient-update helper.

Losses are small closures built by :func:`make_losses` over the network
modules. Only the critic loss is weighted: ``critic_loss(..., w)`` takes the
per-sample weight vector from :mod:`foda_jax.weighting` (all ones = SAC);
SAC never knows which method produced ``w``.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from foda_jax import networks

Array = jax.Array


@struct.dataclass
class Learner:
    """Parameters, optional Polyak target, and optax state of one network."""

    params: Any
    target: Any
    opt_state: Any


def make_learner(params, tx: optax.GradientTransformation, with_target: bool) -> Learner:
    """Wrap freshly initialised ``params`` with an optimiser state (and target copy)."""
    return Learner(params, params if with_target else None, tx.init(params))


def apply_grads(learner: Learner, grads, tx: optax.GradientTransformation) -> Learner:
    """One optimiser step on ``learner`` with ``grads`` (target untouched)."""
    updates, opt_state = tx.update(grads, learner.opt_state, learner.params)
    return learner.replace(params=optax.apply_updates(learner.params, updates), opt_state=opt_state)


def polyak(learner: Learner, tau: float) -> Learner:
    """target <- (1 - tau) target + tau params."""
    target = optax.incremental_update(learner.params, learner.target, tau)
    return learner.replace(target=target)


class SACLosses(NamedTuple):
    """The SAC pieces, as pure functions (see :func:`make_losses`)."""

    policy: Callable  # (actor_params, obs [B,o], key) -> (action [B,a], log_pi [B])
    target: Callable  # (critic_targ, actor_params, alpha, batch, key, gamma) -> y [B]
    critic: Callable  # (critic_params, obs, act, y, w) -> (loss, (q [K,B], abs_td [B]))
    actor: Callable  # (actor_params, critic_params, alpha, obs, key) -> (loss, log_pi)
    alpha: Callable  # (log_alpha, log_pi) -> loss


def soft_target(batch, gamma, alpha, q2, logp2):
    """Clipped double-Q soft target y = r + g (1-term)(q2 - alpha log pi(a'|s')), stop-gradient.

    q2 [B]: min_k Qt_k(s', a') for a' ~ pi(.|s'); logp2 [B]: its log pi."""
    y = batch.reward + gamma * (1.0 - batch.terminated.astype(jnp.float32)) * (q2 - alpha * logp2)
    return jax.lax.stop_gradient(y)


def weighted_td(q, y, w):
    """Critic loss sum_k mean_i w_i (q_ki - y_i)^2 (w stop-gradient) of q [K, B], y, w [B];
    and mean_k |q_ki - y_i| [B]."""
    chex.assert_rank([y, w], 1)
    w = jax.lax.stop_gradient(w)
    loss = jnp.sum(jnp.mean(w[None, :] * (q - y[None, :]) ** 2, axis=1))
    return loss, jnp.mean(jnp.abs(q - y[None, :]), axis=0)


def actor_objective(alpha, logp, q_pi):
    """Actor loss mean_i alpha log pi(a_i|s_i) - min_k Q_k(s_i, a_i); q_pi [K, B], logp [B]."""
    return jnp.mean(alpha * logp - jnp.min(q_pi, axis=0))


def make_losses(actor: networks.Actor, critic: networks.Critic, act_dim: int) -> SACLosses:
    """Build SAC's loss closures for the given modules; target entropy -|A|."""
    target_entropy = -float(act_dim)

    def policy(actor_params, obs, key):
        mean, log_std = actor.apply(actor_params, obs)
        return networks.sample_action(mean, log_std, key)

    def target(critic_targ, actor_params, alpha, batch, key, gamma):
        a2, logp2 = policy(actor_params, batch.next_obs, key)
        q2 = jnp.min(critic.apply(critic_targ, batch.next_obs, a2), axis=0)
        return soft_target(batch, gamma, alpha, q2, logp2)

    def critic_loss(critic_params, obs, act, y, w):
        q = critic.apply(critic_params, obs, act)  # [K, B]
        loss, abs_td = weighted_td(q, y, w)
        return loss, (q, abs_td)

    def actor_loss(actor_params, critic_params, alpha, obs, key):
        a, logp = policy(actor_params, obs, key)
        return actor_objective(alpha, logp, critic.apply(critic_params, obs, a)), logp

    def alpha_loss(log_alpha, log_pi):
        """Temperature loss -log_alpha * (log pi + target_entropy), mean over batch."""
        return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_pi + target_entropy))

    return SACLosses(policy, target, critic_loss, actor_loss, alpha_loss)
