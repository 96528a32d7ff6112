"""The critic's per-sample weights w: the product of each method's factors (:func:`compute_weights`).

The factors' formulas are :mod:`foda_jax.weighting`'s; here each is computed
from the batch and the learners that feed it, when compiled in.
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import jax
import jax.numpy as jnp

from foda_jax import replay, weighting
from foda_jax.agent import Agent
from foda_jax.envs.wrapper import Transition
from foda_jax.train.state import TrainState

Array = jax.Array


def v_next_s0(agent: Agent, value_params, batch: Transition) -> Array:
    """[V(s'); V(s0)] [2N]: Delta's two value-net inputs, one forward over the rows [next_obs; s0]."""
    return agent.value.apply(value_params, jnp.concatenate([batch.next_obs, batch.s0]))


def compute_weights(agent: Agent, state: TrainState, batch: Transition, idx: Array, running_t: Array,
                    key: Array, slow_logits: Optional[Array] = None,
                    v_pair: Optional[Array] = None) -> Tuple[Array, Dict[str, Array]]:
    """The critic weights w [N] for this batch and their diagnostics.

    Each factor is computed only if its learner is compiled in, and applied
    only where its Hyper coefficient switches it on (see foda_jax.weighting).
    ``slow_logits`` [N] are the discriminator's logits of ``batch`` under
    ``state.disc.params`` (:func:`foda_jax.train.learning.learn` passes those of its
    discriminator step); None computes them here. Likewise ``v_pair`` [2N], [V(s'); V(s0)]
    under ``state.value.params`` (from its value-net step).
    """
    cfg, h = agent.cfg, state.hyper
    L = cfg.active_learners
    n = batch.reward.shape[0]
    w = jnp.ones((n,), jnp.float32)
    m: Dict[str, Array] = {}
    if "disc" in L:
        if slow_logits is None:
            slow_logits = agent.disc.apply(state.disc.params, batch.obs, batch.action)
        w = w * weighting.select(h.omega_on, weighting.omega(slow_logits, h.lfiw_temp))
    if "value" in L:
        v = v_pair if v_pair is not None else v_next_s0(agent, state.value.params, batch)
        delta = weighting.foda_delta(batch.ret, batch.terminated, v[:n], v[n:], h.delta_c, h.delta_v)
        factor = weighting.foda_factor_paper if cfg.foda_norm == "paper" else weighting.foda_factor_code
        f, eta = factor(delta, h.inv_eta0)
        w = w * f
        m.update(delta_mean=jnp.mean(delta), eta=eta, f_min=jnp.min(f), **weighting.factor_stats(f, delta, batch.t))
    if "logratio" in L:
        prefix = state.replay.log_ratio[idx]
        f_lr = weighting.logratio_factor(prefix)
        w = w * weighting.select(h.lr_on, f_lr)
        m.update(weighting.logratio_stats(f_lr, prefix, batch.t))
    if "remert" in L:
        hsteps = replay.steps_to_end(state.replay, idx, running_t)
        tau = weighting.remert_tau(hsteps, h.remert_k, h.remert_b, h.remert_lo, h.remert_hi)
        w = w * weighting.select(h.remert_on, tau)
    if "errnet" in L:
        a2, _ = agent.losses.policy(state.actor.params, batch.next_obs, key)
        err_next = agent.errnet.apply(state.errnet.target, batch.next_obs, a2)
        e = weighting.remern_weight(batch.terminated, err_next, cfg.gamma, state.remern_temp)
        w = w * weighting.select(h.remern_on, e)
        m["err_next"] = err_next
    if "per" in L:
        prob = replay.per_probabilities(state.replay, idx, h.per_alpha)
        w = w * weighting.per_weight(prob, replay.size(state.replay).astype(jnp.float32), h.per_beta)
    w = jax.lax.stop_gradient(w)
    m.update(w_mean=jnp.mean(w), w_std=jnp.std(w), w_max=jnp.max(w), ess=weighting.effective_sample_size(w))
    return w, m
