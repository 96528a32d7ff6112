"""Learning from the buffer: one gradient update of every learner, and an iteration's updates.

:func:`learn` samples a batch, updates the auxiliary learners (discriminator,
value net), weighs the batch (:func:`foda_jax.train.weights.compute_weights`),
takes the SAC step and the error net's. :func:`learn_steps` and
:func:`learn_quietly` repeat it in a scan; :func:`learn_many` is an
iteration's updates after warm-up, with a diverged run's learners frozen
(:func:`freeze_diverged`).
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple

import jax
import jax.numpy as jnp

from foda_jax import replay, sac, weighting
from foda_jax.agent import Agent
from foda_jax.branches import branch_per_run
from foda_jax.config import Config
from foda_jax.envs import wrapper
from foda_jax.envs.wrapper import Transition
from foda_jax.train.phases import warming_up
from foda_jax.train.state import LEARNER_FIELDS, LOSS_NAMES, TrainState, all_finite, learners_of
from foda_jax.train.weights import compute_weights, v_next_s0

Array = jax.Array


def _sample(agent: Agent, state: TrainState, key: Array):
    """Slow-batch indices (uniform, or prioritized for PER) and fast-batch indices."""
    cfg = agent.cfg
    k1, k2 = jax.random.split(key)
    if "per" in cfg.active_learners:
        idx = replay.sample_prioritized(state.replay, k1, cfg.batch_size, state.hyper.per_alpha)
    else:
        idx = replay.sample(state.replay, k1, cfg.batch_size)
    fast = replay.sample_recent(state.replay, k2, cfg.batch_size, cfg.fast_size)
    return idx, fast


def _disc_step(agent: Agent, state: TrainState, batch: Transition, fast: Transition):
    """LFIW discriminator update from ONE forward over the rows [fast; batch].

    fast, batch: [N] transitions each, so the forward has 2N rows. Returns
    (updated disc Learner, slow_logits [N] of ``batch`` under the params
    BEFORE the update (stop-gradient; omega's input), losses), or
    (None, None, {}) when no discriminator is compiled in.
    """
    if agent.disc is None:
        return None, None, {}
    n = fast.reward.shape[0]
    obs = jnp.concatenate([fast.obs, batch.obs])
    action = jnp.concatenate([fast.action, batch.action])

    def d_loss(p):
        logits = agent.disc.apply(p, obs, action)  # [2N]: fast rows, then slow rows
        loss, acc = weighting.discriminator_loss(logits[:n], logits[n:])
        return loss, (acc, logits[n:])
    (loss, (acc, slow_logits)), g = jax.value_and_grad(d_loss, has_aux=True)(state.disc.params)
    disc = sac.apply_grads(state.disc, g, agent.critic_tx)
    return disc, jax.lax.stop_gradient(slow_logits), dict(disc_loss=loss, disc_acc=acc)


def _value_step(agent: Agent, state: TrainState, batch: Transition):
    """FoDA's value-net update, and [V(s'); V(s0)] [2N] under the params BEFORE it (Delta's inputs).

    V(s) is regressed on r + g (1-term) V_targ(s'). The forwards under the
    params: [s'; s0] in one and s in another. Returns (updated value Learner,
    [V(s'); V(s0)] stop-gradient, losses), or (None, None, {}) when no value
    net is compiled in.
    """
    if agent.value is None:
        return None, None, {}
    cfg = agent.cfg
    y = weighting.value_target(batch.reward, batch.terminated,
                               agent.value.apply(state.value.target, batch.next_obs), cfg.gamma)
    v_pair = v_next_s0(agent, state.value.params, batch)

    def v_loss(p):
        return jnp.mean((agent.value.apply(p, batch.obs) - y) ** 2)
    loss, g = jax.value_and_grad(v_loss)(state.value.params)
    value = sac.polyak(sac.apply_grads(state.value, g, agent.critic_tx), cfg.tau)
    return value, jax.lax.stop_gradient(v_pair), dict(v_loss=loss)


def _sac_grads(agent: Agent, state: TrainState, batch: Transition, w: Array, alpha: Array, keys):
    """(critic loss, actor loss, q [K,N], abs_td [N], log_pi [N], critic grads, actor grads), both
    gradients at the step's starting parameters, each from its own loss's forwards."""
    cfg, ls = agent.cfg, agent.losses
    y = ls.target(state.critic.target, state.actor.params, alpha, batch, keys[0], cfg.gamma)
    (c_loss, (q, abs_td)), g_c = jax.value_and_grad(ls.critic, has_aux=True)(
        state.critic.params, batch.obs, batch.action, y, w)
    (a_loss, logp), g_a = jax.value_and_grad(ls.actor, has_aux=True)(
        state.actor.params, state.critic.params, alpha, batch.obs, keys[1])
    return c_loss, a_loss, q, abs_td, logp, g_c, g_a


def _sac_step(agent: Agent, state: TrainState, batch: Transition, w: Array, keys):
    """Critic, actor and temperature updates. Returns (state, losses, abs_td).

    Every gradient is taken at the parameters the step starts from (the actor's
    loss reads the critic before this step's critic update, as in the original
    SAC code and Brax's), so the critic's and the actor's updates do not
    depend on each other.
    """
    cfg, ls = agent.cfg, agent.losses
    alpha = jnp.exp(state.log_alpha.params)
    c_loss, a_loss, q, abs_td, logp, g_c, g_a = _sac_grads(agent, state, batch, w, alpha, keys)
    critic = sac.apply_grads(state.critic, g_c, agent.critic_tx)
    actor = sac.apply_grads(state.actor, g_a, agent.actor_tx)
    al_loss, g = jax.value_and_grad(ls.alpha)(state.log_alpha.params, logp)
    log_alpha = sac.apply_grads(state.log_alpha, g, agent.actor_tx)
    critic = sac.polyak(critic, cfg.tau)
    state = state.replace(critic=critic, actor=actor, log_alpha=log_alpha)
    out = dict(critic_loss=c_loss, actor_loss=a_loss, alpha_loss=al_loss, alpha=alpha,
               entropy=-jnp.mean(logp), q_mean=jnp.mean(q))
    return state, out, abs_td


def _aux_step(agent: Agent, state: TrainState, batch: Transition, abs_td: Array, weight_metrics: Dict[str, Array]):
    """The error net's update (batch [N]). Returns (state, losses).

    (The discriminator's and the value net's updates are :func:`_disc_step`
    and :func:`_value_step`.)
    """
    cfg, tx, out = agent.cfg, agent.critic_tx, {}
    if agent.errnet is not None:
        y = weighting.errnet_target(abs_td, batch.terminated, weight_metrics["err_next"], cfg.gamma)
        def e_loss(p):
            pred = agent.errnet.apply(p, batch.obs, batch.action)
            return jnp.mean((pred - jax.lax.stop_gradient(y)) ** 2), pred
        (loss, pred), g = jax.value_and_grad(e_loss, has_aux=True)(state.errnet.params)
        temp = (1 - cfg.tau) * state.remern_temp + cfg.tau * jnp.mean(pred)
        state = state.replace(errnet=sac.polyak(sac.apply_grads(state.errnet, g, tx), cfg.tau),
                        remern_temp=temp)
        out["err_loss"] = loss
    return state, out


def _nonfinite_bits(metrics: Dict[str, Array], w: Array) -> Array:
    """Bitmask (over LOSS_NAMES) of losses / weights that are NaN or Inf."""
    bits = jnp.zeros((), jnp.int32)
    for i, name in enumerate(LOSS_NAMES):
        x = w if name == "weights" else metrics.get(name)
        if x is not None:
            bits = bits | jnp.where(jnp.all(jnp.isfinite(x)), 0, 1 << i).astype(jnp.int32)
    return bits


def learn(agent: Agent, state: TrainState, running_t: Array,
          check: bool = True) -> Tuple[TrainState, Dict[str, Array]]:
    """One gradient update of every learner from a fresh sample of the buffer.

    running_t [num_envs] is the envs' current episode step (ReMERT's h for
    unfinished episodes). Returns the new state and scalar metrics.
    ``check``: set the state's ``nonfinite`` bits from this update's losses
    and weights (:func:`learn_many` checks the mean of several updates
    instead: the same bits, fewer kernels).
    """
    key, k_s, k_w, k_t, k_a = jax.random.split(state.key, 5)
    state = state.replace(key=key)
    idx, fidx = _sample(agent, state, k_s)
    batch, fast = replay.gather(state.replay, idx), replay.gather(state.replay, fidx)
    disc, slow_logits, disc_metrics = _disc_step(agent, state, batch, fast)
    value, v_pair, value_metrics = _value_step(agent, state, batch)
    w, weight_metrics = compute_weights(agent, state, batch, idx, running_t, k_w, slow_logits, v_pair)
    state = state.replace(disc=disc, value=value)  # the SAC step reads neither
    state, m, abs_td = _sac_step(agent, state, batch, w, (k_t, k_a))
    state, aux_metrics = _aux_step(agent, state, batch, abs_td, weight_metrics)
    m.update(disc_metrics)
    m.update(value_metrics)
    m.update(aux_metrics)
    if "per" in agent.cfg.active_learners:
        state = state.replace(replay=replay.set_priority(state.replay, idx, abs_td + 1e-6))
    if check:
        state = state.replace(nonfinite=state.nonfinite | _nonfinite_bits(m, w))
    m.update({k: v for k, v in weight_metrics.items() if k != "err_next"})
    return state, m


def learn_steps(agent: Agent, state: TrainState, running_t: Array, n: int,
                check: bool = True) -> Tuple[TrainState, Dict[str, Array]]:
    """``n`` :func:`learn` steps in one ``lax.scan``; metrics stacked [n].

    ``check`` as in :func:`learn`, at every step.
    """
    return jax.lax.scan(lambda s, _: learn(agent, s, running_t, check), state, None, length=n)


def learn_quietly(agent: Agent, state: TrainState, running_t: Array, n: int) -> TrainState:
    """``n`` :func:`learn` steps in one ``lax.scan`` with no metrics and no non-finite
    check: the new state only (the metrics' reductions are dead code and compile away)."""
    return jax.lax.scan(lambda s, _: (learn(agent, s, running_t, check=False)[0], None),
                        state, None, length=n)[0]


def freeze_diverged(cfg: Config, old: TrainState, new: TrainState, run_axis: Optional[str] = None) -> TrainState:
    """``new`` (``old`` after one iteration's updates) with a diverged run's learners frozen.

    A run diverges at the first iteration whose losses or weights (the ``nonfinite`` bits) or
    whose new learners (:data:`LEARNER_FIELDS`: parameters, targets, optimiser states) hold a
    NaN or Inf: ``diverged_at`` [] becomes that iteration's env step, and from then on its
    learners stay those of ``old`` (their last finite values), whatever its later updates
    compute. A run that has not diverged gets ``new`` bit for bit. ``run_axis`` as in
    :func:`foda_jax.train.chunk.update`: the per-run selects run (:func:`branch_per_run`) only
    while some run is frozen.
    """
    was = old.diverged_at >= 0
    bad = (new.nonfinite != 0) | jnp.logical_not(all_finite(learners_of(new)))
    kept = branch_per_run(was | bad, run_axis, lambda p: p[0], lambda p: p[1], (learners_of(old), learners_of(new)))
    at = jnp.where(was, old.diverged_at, jnp.where(bad, (old.step + 1) * cfg.num_envs, -1)).astype(jnp.int32)
    return new.replace(diverged_at=at, **dict(zip(LEARNER_FIELDS, kept)))


def learn_many(agent: Agent, state: TrainState, running_t: Array, run_axis: Optional[str] = None,
               phase: str = "any"):
    """``cfg.updates_per_iter`` learn steps after warm-up.

    Several updates are :func:`learn_steps` with their metrics averaged
    (``agent.layout.train_metrics`` "mean"), or :func:`learn_quietly` then one
    :func:`learn` whose metrics are the iteration's ("last").

    A run whose iteration goes non-finite is frozen from then on (:func:`freeze_diverged`).

    ``run_axis`` as in :func:`foda_jax.train.chunk.update`: with it, the warm-up test is a real
    branch under the run vmap (no learning computed while no run is ready).
    ``phase`` "learning" / "warmup" compiles no warm-up test at all: the
    caller promises that warm-up is over / not over (see :func:`foda_jax.train.chunk.make_chunk`).
    """
    cfg, n = agent.cfg, agent.cfg.updates_per_iter
    if n == 0:
        return state, {}

    def updates(s):
        if n == 1:  # no inner scan: smaller program, faster compile
            return learn(agent, s, running_t)
        if agent.layout.train_metrics == "last":
            return learn(agent, learn_quietly(agent, s, running_t, n - 1), running_t)
        s, ms = learn_steps(agent, s, running_t, n, check=False)
        m = jax.tree_util.tree_map(lambda x: jnp.mean(x, 0), ms)
        # a mean over the n updates is non-finite iff one of its terms is
        return s.replace(nonfinite=s.nonfinite | _nonfinite_bits(m, m["w_mean"])), m

    def run(s):  # a run that diverges keeps its last finite learners (freeze_diverged)
        new, m = updates(s)
        return freeze_diverged(cfg, s, new, run_axis), m

    if phase == "learning":
        return run(state)
    shape = jax.eval_shape(run, state)[1]
    # before learning starts metrics are NaN (the runner averages with nanmean)
    skip = lambda s: (s, jax.tree_util.tree_map(lambda x: jnp.full(x.shape, jnp.nan, x.dtype), shape))  # noqa: E731
    if phase == "warmup":
        return skip(state)
    ready = jnp.logical_not(warming_up(cfg, state.step))
    if run_axis is None:
        return jax.lax.cond(ready, run, skip, state)
    # under the run vmap a per-run predicate is batched (the cond would become
    # a select that always learns): branch on "some run is ready", then select
    # per run (all runs of a program share the step counter, so it is exact)
    per_run = lambda s: jax.tree_util.tree_map(  # noqa: E731
        lambda a, b: jnp.where(ready, a, b), run(s), skip(s))
    return jax.lax.cond(wrapper.any_over_runs(ready, run_axis), per_run, skip, state)
