"""The jitted trainer: one ``update`` step (act, insert, learn) under ``lax.scan``.

* ``make_update(cfg)`` -> (init, update): ``init(key, hyper) -> TrainState``
  and ``update(state) -> (state, metrics)``, both pure (jit them, vmap them).
* ``make_train(cfg)`` -> ``train(key, hyper) -> (state, metrics)``: the whole
  run as one scan; ``jax.jit(jax.vmap(train))(keys, hypers)`` runs many seeds
  (and hyperparameters / methods) in one program.
* ``learn`` is the gradient step alone, shared with host-stepped families.

``python -m foda_jax.train`` runs the CLI (:mod:`foda_jax.cli`).
"""
from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
from flax import struct

from foda_jax import logratio, replay, sac
from foda_jax import weighting
from foda_jax.agent import Agent, build, compiler_options  # noqa: F401  (build re-exported)
from foda_jax.config import Config, Hyper
from foda_jax.envs import wrapper
from foda_jax.envs.wrapper import EnvState, Transition, example_transition  # noqa: F401  (re-exported)

Array = jax.Array
# Bits of TrainState.nonfinite, in this order (the runner names them).
LOSS_NAMES = ("critic_loss", "actor_loss", "alpha_loss", "weights", "disc_loss", "v_loss", "err_loss")


@struct.dataclass
class TrainState:
    """All state of one run. Optional learners are None when not compiled in."""

    actor: sac.Learner
    critic: sac.Learner
    log_alpha: sac.Learner
    disc: Optional[sac.Learner]
    value: Optional[sac.Learner]
    errnet: Optional[sac.Learner]
    actor_old: Optional[Any]  # foda-lr: pi_old, the actor params of the last snapshot; None if not compiled in
    remern_temp: Array  # float32 [] running mean of the error net's output
    replay: replay.ReplayState
    env: Optional[EnvState]
    key: Array
    step: Array  # int32 [] scan iterations done (env steps per env)
    nonfinite: Array  # int32 [] bitmask over LOSS_NAMES, sticky
    diverged_at: Array  # int32 [] env step at which the run diverged (its learners frozen since); -1: never
    hyper: Hyper


def _aux_learner(agent: Agent, net, key: Array, *inputs, target: bool) -> Optional[sac.Learner]:
    """A Learner for optional network ``net`` (None when not compiled in)."""
    if net is None:
        return None
    return sac.make_learner(net.init(key, *inputs), agent.critic_tx, target)


def init_state(agent: Agent, key: Array, hyper: Hyper) -> TrainState:
    """Fresh TrainState: networks, optimisers, empty buffer, reset envs."""
    cfg, spec = agent.cfg, agent.spec
    keys = jax.random.split(key, 7)
    obs = jnp.zeros((1, spec.obs_dim), jnp.float32)
    act = jnp.zeros((1, spec.act_dim), jnp.float32)
    env_state = None if spec.family == "host" else wrapper.batch_reset(spec, keys[5], cfg.num_envs)
    actor = sac.make_learner(agent.actor.init(keys[0], obs), agent.actor_tx, False)
    return TrainState(
        actor=actor,
        critic=sac.make_learner(agent.critic.init(keys[1], obs, act), agent.critic_tx, True),
        log_alpha=sac.make_learner(jnp.zeros((), jnp.float32), agent.actor_tx, False),
        disc=_aux_learner(agent, agent.disc, keys[2], obs, act, target=False),
        value=_aux_learner(agent, agent.value, keys[3], obs, target=True),
        errnet=_aux_learner(agent, agent.errnet, keys[4], obs, act, target=True),
        actor_old=actor.params if "logratio" in cfg.active_learners else None,
        remern_temp=jnp.asarray(10.0, jnp.float32),
        replay=replay.init(example_transition(spec), cfg.buffer_size, "logratio" in cfg.active_learners),
        env=env_state,
        key=keys[6],
        step=jnp.zeros((), jnp.int32),
        nonfinite=jnp.zeros((), jnp.int32),
        diverged_at=jnp.full((), -1, jnp.int32),
        hyper=hyper,
    )


def act(agent: Agent, actor_params, obs: Array, key: Array, explore: Array) -> Array:
    """Actions [E, act] for obs [E, obs]: uniform if ``explore``, else pi's sample."""
    k1, k2 = jax.random.split(key)
    a, _ = agent.losses.policy(actor_params, obs, k1)
    rand = jax.random.uniform(k2, a.shape, jnp.float32, -1.0, 1.0)
    return jnp.where(explore, rand, a)


def insert(agent: Agent, buffer: replay.ReplayState, trans: Transition) -> replay.ReplayState:
    """Add one batch of transitions; record finished episodes if ReMERT needs h."""
    buffer = replay.add(buffer, trans, prioritized="per" in agent.cfg.active_learners)
    if "remert" in agent.cfg.active_learners:
        buffer = replay.close_episodes(buffer, trans, agent.spec.episode_length)
    return buffer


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


def _v_next_s0(agent: Agent, value_params, batch: Transition) -> Array:
    """[V(s'); V(s0)] [2N]: Delta's two value-net inputs, one forward over the rows [next_obs; s0]."""
    return agent.value.apply(value_params, jnp.concatenate([batch.next_obs, batch.s0]))


def compute_weights(agent: Agent, state: TrainState, batch: Transition, idx: Array, running_t: Array,
                    key: Array, slow_logits: Optional[Array] = None,
                    v_pair: Optional[Array] = None) -> Tuple[Array, Dict[str, Array]]:
    """The critic weights w [N] for this batch and their diagnostics.

    Each factor is computed only if its learner is compiled in, and applied
    only where its Hyper coefficient switches it on (see foda_jax.weighting).
    ``slow_logits`` [N] are the discriminator's logits of ``batch`` under
    ``state.disc.params`` (``learn`` passes those of :func:`_disc_step`); None
    computes them here. Likewise ``v_pair`` [2N], [V(s'); V(s0)] under
    ``state.value.params`` (from :func:`_value_step`).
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
        v = v_pair if v_pair is not None else _v_next_s0(agent, state.value.params, batch)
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
    v_pair = _v_next_s0(agent, state.value.params, batch)

    def v_loss(p):
        return jnp.mean((agent.value.apply(p, batch.obs) - y) ** 2)
    loss, g = jax.value_and_grad(v_loss)(state.value.params)
    value = sac.polyak(sac.apply_grads(state.value, g, agent.critic_tx), cfg.tau)
    return value, jax.lax.stop_gradient(v_pair), dict(v_loss=loss)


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


# The TrainState fields of a run's learners: what a diverged run keeps at its last finite values
# (parameters, Polyak targets, optimiser states, ReMERN's running temperature). Its env, buffer
# (transitions, PER priorities, foda-lr's L and pi_old snapshot), key and counters go on.
LEARNER_FIELDS = ("actor", "critic", "log_alpha", "disc", "value", "errnet", "remern_temp")


def learners_of(state: TrainState) -> Tuple:
    """The :data:`LEARNER_FIELDS` of ``state``, in that order (None where not compiled in)."""
    return tuple(getattr(state, f) for f in LEARNER_FIELDS)


def all_finite(tree) -> Array:
    """bool []: every element of every floating-point leaf of ``tree`` is finite (True if none)."""
    ok = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(ok)) if ok else jnp.asarray(True)


def freeze_diverged(cfg: Config, old: TrainState, new: TrainState, run_axis: Optional[str] = None) -> TrainState:
    """``new`` (``old`` after one iteration's updates) with a diverged run's learners frozen.

    A run diverges at the first iteration whose losses or weights (the ``nonfinite`` bits) or
    whose new learners (:data:`LEARNER_FIELDS`: parameters, targets, optimiser states) hold a
    NaN or Inf: ``diverged_at`` [] becomes that iteration's env step, and from then on its
    learners stay those of ``old`` (their last finite values), whatever its later updates
    compute. A run that has not diverged gets ``new`` bit for bit. ``run_axis`` as in
    :func:`update`: the per-run selects run (:func:`_branch`) only while some run is frozen.
    """
    was = old.diverged_at >= 0
    bad = (new.nonfinite != 0) | jnp.logical_not(all_finite(learners_of(new)))
    kept = _branch(was | bad, run_axis, lambda p: p[0], lambda p: p[1], (learners_of(old), learners_of(new)))
    at = jnp.where(was, old.diverged_at, jnp.where(bad, (old.step + 1) * cfg.num_envs, -1)).astype(jnp.int32)
    return new.replace(diverged_at=at, **dict(zip(LEARNER_FIELDS, kept)))


def refresh_log_ratio(agent: Agent, state: TrainState) -> Tuple[Array, Any]:
    """foda-lr's refresh: (every slot's prefix log-ratio L [capacity] between the actor
    snapshot ``actor_old`` and the current actor, the new snapshot = current actor params).

    See :mod:`foda_jax.logratio` (segments, truncation, blocks).
    """
    cfg = agent.cfg
    buf = logratio.refresh(agent.actor, state.actor.params, state.actor_old, state.replay,
                           cfg.num_envs, cfg.lr_block)
    return buf.log_ratio, state.actor.params


def _branch(due: Array, run_axis: Optional[str], when_due: Callable, otherwise: Callable, state):
    """``when_due(state)`` where ``due`` [] (per run) holds, else ``otherwise(state)``: one
    ``lax.cond``, kept a real branch under the run vmap by testing "some run is due" and
    selecting per run inside it (as :func:`learn_many` does for warm-up)."""
    if run_axis is None:
        return jax.lax.cond(due, when_due, otherwise, state)

    def per_run(s):
        return jax.tree_util.tree_map(lambda a, b: jnp.where(due, a, b), when_due(s), otherwise(s))
    return jax.lax.cond(wrapper.any_over_runs(due, run_axis), per_run, otherwise, state)


def maybe_refresh(agent: Agent, state: TrainState, run_axis: Optional[str] = None,
                  phase: str = "any") -> TrainState:
    """foda-lr's schedule: snapshot pi_old, and refresh the buffer's L, on the due iterations.

    With R = ``cfg.lr_refresh_iters`` and G = ``cfg.lr_gap_iters`` (G <= R):
    the actor is snapshotted (``actor_old``) at iterations with
    ``(step + G) % R == 0`` and the buffer refreshed (:func:`refresh_log_ratio`,
    which also snapshots) at ``step % R == 0`` once warm-up is over, so each
    refresh measures the policy's change over the last G iterations (all of
    them if G = R). Every run of a program shares the step counter, so the
    same iterations are due in every run. ``run_axis`` / ``phase`` as in
    :func:`learn_many` (real branches under the run vmap, none in "warmup",
    where the actor does not change).
    """
    cfg = agent.cfg
    if "logratio" not in cfg.active_learners or phase == "warmup":
        return state
    refresh_due = state.step % cfg.lr_refresh_iters == 0
    if phase != "learning":
        refresh_due = refresh_due & (state.step * cfg.num_envs >= cfg.warmup_steps)
    snap_due = (state.step + cfg.lr_gap_iters) % cfg.lr_refresh_iters == 0

    def fields(s):
        return s.replay.log_ratio, s.actor_old
    log_ratio, actor_old = _branch(refresh_due, run_axis, lambda s: refresh_log_ratio(agent, s), fields, state)
    if cfg.lr_gap_iters < cfg.lr_refresh_iters:  # else the refresh's own snapshot is the one
        actor_old = _branch(snap_due, run_axis, lambda s: s.actor.params, lambda s: s.actor_old,
                            state.replace(actor_old=actor_old))
    return state.replace(replay=state.replay.replace(log_ratio=log_ratio), actor_old=actor_old)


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


def act_step(agent: Agent, state: TrainState, obs: Array) -> Tuple[TrainState, Array]:
    """Split the run's key and pick actions [E, act] for obs [E, obs] as :func:`update` does
    (the host loop's acting half of an iteration, for envs stepped outside the program)."""
    key, k_act = jax.random.split(state.key)
    explore = warming_up(agent.cfg, state.step)
    return state.replace(key=key), act(agent, state.actor.params, obs, k_act, explore)


def host_step(agent: Agent, state: TrainState, trans: Transition, running_t: Array, next_obs: Array,
              run_axis: Optional[str] = None):
    """One iteration of a host-stepped env: insert ``trans`` [E], refresh if due
    (:func:`maybe_refresh`), learn, count the step, act on
    ``next_obs`` [E, obs]. Returns (state, next actions [E, act], learn metrics).

    With :func:`act_step` before the first call, the key splits and step
    counts are those of :func:`update`. ``run_axis`` as in :func:`update`.
    """
    state = state.replace(replay=insert(agent, state.replay, trans))
    state = maybe_refresh(agent, state, run_axis)
    state, m = learn_many(agent, state, running_t, run_axis)
    state = state.replace(step=state.step + 1)
    state, actions = act_step(agent, state, next_obs)
    return state, actions, m


PHASES = ("any", "warmup", "learning")  # what a chunk's iterations are known to be (see make_chunk)


def _check_phase(phase: str) -> None:
    """ValueError unless ``phase`` is one of :data:`PHASES`."""
    if phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")


def learn_many(agent: Agent, state: TrainState, running_t: Array, run_axis: Optional[str] = None,
               phase: str = "any"):
    """``cfg.updates_per_iter`` learn steps after warm-up.

    Several updates are :func:`learn_steps` with their metrics averaged
    (``cfg.train_metrics`` "mean"), or :func:`learn_quietly` then one
    :func:`learn` whose metrics are the iteration's ("last").

    A run whose iteration goes non-finite is frozen from then on (:func:`freeze_diverged`).

    ``run_axis`` as in :func:`update`: with it, the warm-up test is a real
    branch under the run vmap (no learning computed while no run is ready).
    ``phase`` "learning" / "warmup" compiles no warm-up test at all: the
    caller promises that warm-up is over / not over (see :func:`make_chunk`).
    """
    cfg, n = agent.cfg, agent.cfg.updates_per_iter
    if n == 0:
        return state, {}

    def updates(s):
        if n == 1:  # no inner scan: smaller program, faster compile
            return learn(agent, s, running_t)
        if cfg.train_metrics == "last":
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


def update(agent: Agent, state: TrainState, run_axis: Optional[str] = None,
           phase: str = "any") -> Tuple[TrainState, Dict[str, Array]]:
    """One iteration: every env takes one step, the batch is stored, foda-lr's
    buffer refresh runs if due (:func:`maybe_refresh`), then learn.

    ``run_axis``: the ``axis_name`` of an enclosing ``jax.vmap`` over runs,
    if any; the env resets are then computed only on steps where some episode
    of some run ended (see :func:`foda_jax.envs.wrapper.batch_step`). The
    result is the same either way. ``phase``: see :func:`make_chunk`.
    """
    cfg = agent.cfg
    _check_phase(phase)
    key, k_act = jax.random.split(state.key)
    explore = {"warmup": True, "learning": False}.get(phase, warming_up(cfg, state.step))
    actions = act(agent, state.actor.params, state.env.obs, k_act, explore)
    env, trans = wrapper.batch_step(agent.spec, state.env, actions, run_axis)
    state = state.replace(env=env, key=key, replay=insert(agent, state.replay, trans))
    state = maybe_refresh(agent, state, run_axis, phase)
    state, m = learn_many(agent, state, env.t, run_axis, phase)
    done = (trans.terminated | trans.truncated).astype(jnp.float32)
    m.update(reward=jnp.mean(trans.reward), episodes_done=jnp.sum(done),
             return_sum=jnp.sum(done * trans.ret))
    return state.replace(step=state.step + 1), m


def make_update(cfg: Config, agent: Optional[Agent] = None):
    """Notebook API: (init, update) for ``cfg``, both jitted.

    ``init(key, hyper) -> TrainState``; ``update(state) -> (state, metrics)``; both compile
    with the agent's XLA options (``cfg.concurrent_kernels``: :func:`foda_jax.agent.compiler_options`).
    """
    agent = agent if agent is not None else build(cfg)
    options = compiler_options(agent.cfg)
    return (jax.jit(lambda k, h: init_state(agent, k, h), compiler_options=options),
            jax.jit(lambda s: update(agent, s), compiler_options=options))


RUN_AXIS = "run"  # axis_name of the runner's vmap over runs


def make_chunk(agent: Agent, length: int, run_axis: Optional[str] = None, phase: str = "any") -> Callable:
    """``chunk(state) -> (state, metrics[length])``: ``length`` updates in one scan.

    Vmap it with ``axis_name=run_axis`` when ``run_axis`` is given (the
    runner's programs do, with :data:`RUN_AXIS`). ``phase`` (one of :data:`PHASES`):
    "any" tests at every iteration whether warm-up is over; "warmup" and
    "learning" compile that test away (no branch, no predicate read back to
    the host on a GPU), for a chunk whose every iteration is known to be
    before / after ``cfg.warmup_steps`` (:func:`chunk_phase` says which).
    The result is the same as "any"'s on such a chunk (to float rounding:
    XLA fuses the program differently). :func:`foda_jax.runner.loop.run_phase`
    says which the scan loop runs.
    """
    _check_phase(phase)

    def chunk(state):
        return jax.lax.scan(lambda s, _: update(agent, s, run_axis, phase), state, None, length=length)
    return chunk


def warming_up(cfg: Config, step):
    """The warm-up test: whether scan iteration ``step`` (int32 [], traced or not) is before
    ``cfg.warmup_steps`` env steps (it acts uniformly at random and does not learn)."""
    return step * cfg.num_envs < cfg.warmup_steps


def first_learning_iter(cfg: Config) -> int:
    """Index of the first scan iteration that learns (the first for which :func:`warming_up`
    is false): ceil(warmup_steps / num_envs)."""
    return -(-cfg.warmup_steps // cfg.num_envs)


def iters_total(cfg: Config) -> int:
    """Scan iterations of a whole run (one iteration = ``num_envs`` env steps), at least 1."""
    return max(1, cfg.total_steps // cfg.num_envs)


def chunk_phase(cfg: Config, it: int, n: int) -> str:
    """The :data:`PHASES` entry of iterations ``[it, it + n)``: "warmup" if none of them
    learns, "learning" if all do, else "any"."""
    first = first_learning_iter(cfg)
    if it >= first:
        return "learning"
    if it + n <= first:
        return "warmup"
    return "any"


def make_train(cfg: Config, agent: Optional[Agent] = None, run_axis: Optional[str] = None) -> Callable:
    """``train(key, hyper) -> (final TrainState, per-iteration metrics)``: pure, jittable.

    Runs ``total_steps // num_envs`` iterations in a single ``lax.scan``.
    For many runs, ``jax.vmap(make_train(cfg, run_axis=RUN_AXIS),
    axis_name=RUN_AXIS)(keys, hypers)`` keeps env resets and the warm-up test
    real branches (a plain ``jax.vmap(make_train(cfg))`` gives the same
    result but computes a reset every step, which is slow for Playground's
    DM Control tasks).
    """
    agent = agent if agent is not None else build(cfg)
    iters = iters_total(cfg)

    def train(key, hyper):
        return make_chunk(agent, iters, run_axis)(init_state(agent, key, hyper))
    return train


def make_eval(agent: Agent, episodes: int) -> Callable:
    """``evaluate(actor_params, key) -> mean return`` of the mean action (tanh(mu)).

    Runs ``episodes`` envs in parallel for one full episode each; returns are
    counted up to each env's first termination or truncation. Envs are not
    reset (an ended env keeps stepping, its rewards masked out).
    """
    spec = agent.spec

    def evaluate(actor_params, key):
        env = wrapper.batch_reset(spec, key, episodes)

        def body(carry, _):
            env, alive, total = carry
            mean, _ = agent.actor.apply(actor_params, env.obs)
            env, tr = wrapper.batch_advance(spec, env, jnp.tanh(mean))
            total = total + jnp.where(alive > 0, tr.reward, 0.0)
            alive = alive * (1.0 - (tr.terminated | tr.truncated).astype(jnp.float32))
            return (env, alive, total), None

        init = (env, jnp.ones((episodes,)), jnp.zeros((episodes,)))
        (_, _, total), _ = jax.lax.scan(body, init, None, length=spec.episode_length)
        return jnp.mean(total)
    return evaluate
