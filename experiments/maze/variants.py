"""The FoDA weight variants compared with d_post at a snapshot of a run.

A variant is (increment, value, scale):

* increment: which Delta (``estimators``): ``advantage`` (exact A_k of Q_k),
  ``telescoped`` (the paper's Delta~ = C_t + V(s_{t+1}) - V(s_0)) or ``td``
  (D_t, the prefix sum of one-step TD errors r + gamma V(s') - V(s));
* value: the V inside Delta~ or D: ``learned`` (TD(0) on the replay buffer,
  ``tabular.td_value_fit``), ``true`` (V^{pi_k}, exact) or ``critic``
  (E_{pi_k} Q_k, the learner's own Q);
* scale: how Delta becomes a weight (``weights``): ``kappa`` (max(0, 1 +
  Delta / kappa), Theorem 5.2's factor), ``literal`` ((1 - gamma) / kappa,
  Eq. 10 read literally), ``paper`` (Algorithm 1's in-batch eta =
  1 / (eta0 mean|Delta|), eta0 = 10), ``code`` (the authors' code,
  f = 1 + eta0 max(Delta, 0) / sum_batch max(Delta, 0), eta0 = 7.5, batch
  256), ``fit`` (``weights.policy_fit_eta``: the slope of the policy's
  actual per-step log-ratio on the increment), ``affine`` (the same fit with
  an intercept, ``weights.policy_fit_affine``) or ``unit`` (eta = 1, for the
  increment ``log_ratio`` = log pi_{k+1}(a|s) - log pi_k(a|s) itself, the
  first-order term of per-decision importance sampling).

The weight multiplies the on-policy weight omega; in the maze omega is exact,
so omega * f on replay samples is f on fresh pi_k episodes.  The in-batch
scales (paper, code, fit) are computed, as in the deep-RL code, on replay
samples: episodes of pi_j, j uniform in 0..k (the buffer's expected mixture:
every iteration adds the same number of episodes), with Delta under the
current V and Q.  The policy fits use the omega-weighted batch, i.e. the
fresh pi_k episodes.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments.maze import estimators as es
from experiments.maze import tabular as tb
from experiments.maze import weights as wt

ETA0_PAPER = 10.0
ETA0_CODE = 7.5
BATCH = 256  # the deep-RL batch size, for the in-batch scales
N_POOL = 4096  # replay batches drawn for the in-batch scales


class Variant(NamedTuple):
    """One FoDA weight: increment, value and scale names (module doc)."""

    increment: str
    value: str | None
    scale: str


VARIANTS = {
    # Exact advantages with Theorem 5.2's scale, and Eq. 10 read literally.
    "foda": Variant("advantage", None, "kappa"),
    "foda_paper_eta": Variant("advantage", None, "literal"),
    # The deployed estimator (Algorithm 1 and the authors' code).
    "exact_paper": Variant("advantage", None, "paper"),
    "tilde_learned_paper": Variant("telescoped", "learned", "paper"),
    "tilde_learned_code": Variant("telescoped", "learned", "code"),
    "tilde_true_paper": Variant("telescoped", "true", "paper"),
    "tilde_true_code": Variant("telescoped", "true", "code"),
    # One change at a time: Delta~ with Theorem 5.2's scale, the TD prefix
    # with the in-batch scale.
    "foda_practical": Variant("telescoped", "critic", "kappa"),
    "tilde_true_kappa": Variant("telescoped", "true", "kappa"),
    "td_true_paper": Variant("td", "true", "paper"),
    # Corrected candidates.
    "td_learned_kappa": Variant("td", "learned", "kappa"),
    "td_true_kappa": Variant("td", "true", "kappa"),
    "td_learned_fit": Variant("td", "learned", "fit"),
    "td_true_fit": Variant("td", "true", "fit"),
    "td_learned_affine": Variant("td", "learned", "affine"),
    "exact_fit": Variant("advantage", None, "fit"),
    "logratio_unit": Variant("log_ratio", None, "unit"),
}
# What each variant is, for tables and legends.
LABELS = {
    "foda": "exact Δ, 1 + Δ/κ",
    "foda_paper_eta": "exact Δ, 1 + (1-γ)Δ/κ (Eq. 10 literal)",
    "exact_paper": "exact Δ, paper in-batch η (η0 = 10)",
    "tilde_learned_paper": "Δ̃ learned V, paper in-batch η",
    "tilde_learned_code": "Δ̃ learned V, code form (η0 = 7.5)",
    "tilde_true_paper": "Δ̃ true V^πk, paper in-batch η",
    "tilde_true_code": "Δ̃ true V^πk, code form",
    "foda_practical": "Δ̃ with V = E_πk Q_k, 1 + Δ̃/κ",
    "tilde_true_kappa": "Δ̃ true V^πk, 1 + Δ̃/κ",
    "td_true_paper": "TD prefix D, true V^πk, paper in-batch η",
    "td_learned_kappa": "TD prefix D, learned V, 1 + D/κ",
    "td_true_kappa": "TD prefix D, true V^πk, 1 + D/κ",
    "td_learned_fit": "TD prefix D, learned V, η fitted to the policy change",
    "td_true_fit": "TD prefix D, true V^πk, η fitted to the policy change",
    "td_learned_affine": "TD prefix D, learned V, fitted η and intercept b",
    "exact_fit": "exact Δ, η fitted to the policy change",
    "logratio_unit": "1 + Σ log(π_k+1/π_k) (prefix log-ratio)",
}
INCREMENTS = tuple(sorted({(v.increment, v.value) for v in VARIANTS.values()},
                          key=str))
LINEAR_SCALES = ("kappa", "literal", "paper", "fit", "affine", "unit")


def increment_tables(maze, pi, Q, V_learned, kappa) -> np.ndarray:
    """[len(INCREMENTS), S, A, S + 1] float64 increment tables h at a
    snapshot: pi = pi_k, Q = Q_k [S, A], V_learned [S]; ``log_ratio`` is
    log pi_{k+1} - log pi_k of the pseudo-update with kappa."""
    values = dict(learned=np.asarray(V_learned, np.float64),
                  true=tb.state_values(tb.q_values(maze, pi), pi),
                  critic=tb.state_values(Q, pi))
    tables = []
    for inc, value in INCREMENTS:
        if inc == "advantage":
            tables.append(es.advantage_increment(maze, tb.advantage(Q, pi)))
        elif inc == "log_ratio":
            diff = tb.kl_update_log(np.log(pi), Q, kappa) - np.log(pi)
            tables.append(es.advantage_increment(maze, diff))
        else:
            discount = 1.0 if inc == "telescoped" else maze.gamma
            tables.append(es.value_increment(maze, values[value], discount))
    return np.stack(tables)


def _batch_pool(key, mask, shape, n_pool):
    """Random replay batches for the in-batch scales.

    mask: [E_rep, H] the replay steps taken.  Returns (idx [n_pool,
    BATCH - 1] flat indices of replay steps drawn uniformly from the
    taken ones, pick [shape] the pool batch each fresh sample joins).
    """
    k_pool, k_pick = jax.random.split(key)
    cum = jnp.cumsum(mask.ravel())
    u = jax.random.uniform(k_pool, (n_pool, BATCH - 1)) * cum[-1]
    idx = jnp.minimum(jnp.searchsorted(cum, u, side="right"), cum.shape[0] - 1)
    return idx, jax.random.randint(k_pick, shape, 0, n_pool)


def _rest_of_batch(values, pool):
    """For each fresh sample: the sum of replay ``values`` [E_rep, H] over
    the other BATCH - 1 members of its batch (``_batch_pool``)."""
    idx, pick = pool
    return values.ravel()[idx].sum(-1)[pick]


def _scale(variant, kappa, gamma, d_on, replay, fresh, pool):
    """(eta, b) of a variant: eta a scalar or a per-sample [E, H] table (the
    in-batch scales), b the per-step intercept of ``affine`` (0 otherwise).

    d_on: Delta on the pi_k episodes (each one stands for an omega-weighted
    replay sample); replay = (Delta, mask) on the replay episodes: the other
    members of a sample's batch, for the in-batch scales ``paper`` and
    ``code``, which therefore see the sample itself plus BATCH - 1
    replay steps, as in a uniform replay batch; fresh = (increment,
    log-ratio, mask) on the pi_k episodes (the omega-weighted batch), for the
    policy fits.
    """
    fixed = dict(kappa=1.0 / kappa, literal=(1.0 - gamma) / kappa, unit=1.0)
    if variant.scale in fixed:
        return fixed[variant.scale], 0.0
    delta_rep, mask_rep = replay
    if variant.scale == "paper":
        rest = _rest_of_batch(jnp.abs(delta_rep) * mask_rep, pool)
        mean_abs = (jnp.abs(d_on) + rest) / BATCH
        return 1.0 / (ETA0_PAPER * mean_abs + 1e-8), 0.0
    if variant.scale == "code":
        rest = _rest_of_batch(jnp.maximum(delta_rep, 0.0) * mask_rep, pool)
        return ETA0_CODE / (jnp.maximum(d_on, 0.0) + rest + 1e-5), 0.0
    inc, log_ratio, mask = fresh
    if variant.scale == "fit":
        return wt.policy_fit_eta(log_ratio, inc, mask), 0.0
    return wt.policy_fit_affine(log_ratio, inc, mask)


def _factor(variant, delta, eta, b):
    """f for a variant from Delta [E, H] and its scale (eta, b)."""
    if variant.scale == "code":
        return wt.code_factor(delta, eta)
    step = jnp.arange(delta.shape[-1], dtype=jnp.float32)
    return wt.affine_factor(delta, step, eta, b)


def _replay_rollouts(maze, horizon, key, log_pis):
    """One episode per row of log_pis [n, S, A] -> Trajectories [n, H]."""
    def one(k, lp):
        t = tb.rollout(k, maze.trans_ext(), lp, maze.start, 1, horizon)
        return jax.tree.map(lambda x: x[0], t)
    return jax.vmap(one)(jax.random.split(key, log_pis.shape[0]), log_pis)


@functools.partial(jax.jit, static_argnames=("maze", "horizon", "n_eval"))
def sampled_counts(maze, horizon, n_eval, kappa, log_pi, log_post, tables,
                   replay_log_pis, key):
    """Rollouts and (weighted) [S, A] step counts of every variant.

    Args: kappa; log_pi, log_post [S, A] (pi_k and pi_{k+1}); tables from
    ``increment_tables``; replay_log_pis [n_replay, S, A] (the policy of each
    replay episode); a key.  Returns (counts: dict name -> [S, A] for post,
    on_policy, on_policy_2 and every variant; etas: name -> [3] (eta, b,
    size): eta the scale (for the in-batch scales its mean over the pi_k
    samples), b the per-step intercept of the ``affine`` scale (0 for the
    others), size = mean |f - 1| over the pi_k samples).
    """
    n_s, n_a = log_pi.shape
    sets = jax.vmap(lambda k, lp: tb.rollout(
        k, maze.trans_ext(), lp, maze.start, n_eval, horizon))(
        jax.random.split(key, 3), jnp.stack([log_pi, log_pi, log_post]))
    on, on2, post = (jax.tree.map(lambda x, i=i: x[i], sets)
                     for i in range(3))
    rep = _replay_rollouts(maze, horizon, jax.random.fold_in(key, 1),
                           replay_log_pis)
    mask_rep = rep.alive.astype(jnp.float32)
    mask_on = on.alive.astype(jnp.float32)
    lr_on = es.log_ratio(log_pi, log_post, on)
    deltas, steps = {}, {}
    for i, key_inc in enumerate(INCREMENTS):
        h = jnp.asarray(tables[i], jnp.float32)
        deltas[key_inc] = (es.trajectory_sums(on, h),
                           es.trajectory_sums(rep, h))
        steps[key_inc] = h[on.states, on.actions, on.next_states] * mask_on

    def counts(traj, w=None):
        return tb.visitation_counts(traj, n_s, n_a, w)

    out = dict(post=counts(post), on_policy=counts(on),
               on_policy_2=counts(on2))
    pool = _batch_pool(jax.random.fold_in(key, 2), mask_rep, mask_on.shape,
                       N_POOL)
    etas = {}
    for name, v in VARIANTS.items():
        d_on, d_rep = deltas[(v.increment, v.value)]
        eta, b = _scale(v, kappa, maze.gamma, d_on, (d_rep, mask_rep),
                        (steps[(v.increment, v.value)], lr_on, mask_on), pool)
        f = _factor(v, d_on, eta, b)
        out[name] = counts(on, f)
        # Reported: eta (its mean over the pi_k samples where it varies per
        # sample), b, and the size of the reweighting mean |f - 1|.
        eta = wt.masked_mean(jnp.broadcast_to(eta, d_on.shape), mask_on)
        size = wt.masked_mean(jnp.abs(f - 1.0), mask_on)
        etas[name] = jnp.stack([eta, jnp.float32(b), size])
    return out, etas


def exact_variants(maze, horizon, pi, tables, etas) -> dict:
    """Exact expected-count distributions of the linear variants.

    sum_{t<H} (d_t + eta m_t) (clipped at 0, normalised to a state
    distribution) with m_t the exact mass of each variant's Delta
    (``estimators.increment_masses``) and eta its scale (the in-batch scales
    and policy fits are the scalars measured on the rollouts); the affine
    scale adds b (t + 1) d_t.  The ``code`` scale is
    not linear in Delta and has no exact counterpart here.
    Returns dict name -> [S] float64.
    """
    masses = {key: es.increment_masses(maze, pi, tables[i], horizon)
              for i, key in enumerate(INCREMENTS)}
    out = {}
    for name, v in VARIANTS.items():
        if v.scale not in LINEAR_SCALES:
            continue
        d_t, m_t = masses[(v.increment, v.value)]
        eta, b = float(etas[name][0]), float(etas[name][1])
        steps = np.arange(1, horizon + 1, dtype=np.float64)[:, None, None]
        mass = (d_t * (1.0 + b * steps) + eta * m_t).sum(0)
        out[name] = tb.normalise(np.maximum(mass, 0.0).sum(-1))
    return out
