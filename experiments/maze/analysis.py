"""Figure 4 distributions and the exact kappa sweep (Theorem 5.2).

At a snapshot (pi_k, Q_k, replay buffer) of a learner's run, the post-update
policy is the pseudo-update of Eq. 7/8, pi_{k+1} = pi_k exp(Q_k / kappa), and
every training distribution is compared with its state visitation d_post.
Visitation here is "by counting": the share of all steps (within the time
limit H) spent in each state, as a uniform replay sampler would see it.  The
exact counterparts replace counts by expected counts sum_{t<H} d_t.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments.maze import tabular as tb
from experiments.maze import variants as vr

# Distributions compared with d_post, in table order: the buffer, on-policy
# and every FoDA variant of ``variants.VARIANTS``.
DISTRIBUTIONS = ("buffer", "on_policy") + tuple(vr.VARIANTS)


def _state_dist(counts_sa) -> np.ndarray:
    """[S, A] (weighted) step counts -> [S] float64 normalised state shares."""
    return tb.normalise(np.asarray(counts_sa, np.float64).sum(-1))


def _policies(log_pi_hist) -> np.ndarray:
    """[K, S, A] log-policies -> float64 policies, renormalised."""
    pis = np.exp(np.asarray(log_pi_hist, np.float64))
    return pis / pis.sum(-1, keepdims=True)


def snapshot(maze, horizon, kappa, hist_seed, k, key, n_eval, n_replay):
    """Every training distribution at iteration k of one run, vs d_post.

    Args: hist_seed: one seed's learner history (``log_pi`` [K, S, A],
    ``Q`` [K, S, A], ``V`` [K, S], ``buffer`` [K, S, A]); k the snapshot;
    a key; n_eval episodes per rollout set; n_replay replay episodes for the
    in-batch scales.  The post-update policy is the pseudo-update of Eq. 7/8,
    pi_{k+1} = pi_k exp(Q_k / kappa).  Returns dict with
      sampled: name -> [S] state shares by counting rollouts: ``post``,
        ``on_policy``, ``on_policy_2`` (an independent set: TV(on_policy,
        on_policy_2) is the sampling-noise floor), the learner's ``buffer``
        and every variant (the pi_k rollouts reweighted);
      exact: name -> [S] expected-count counterparts: ``post``, ``buffer``
        (the mixture of pi_0 .. pi_k), ``on_policy`` and the linear variants;
      eta: variant name -> [eta, b, size]: the scale it used, the affine
        scale's per-step intercept (else 0) and the size mean |f - 1| of the
        reweighting on the pi_k samples.
    """
    pis = _policies(hist_seed["log_pi"][:k + 1])
    pi = pis[k]
    Q = np.asarray(hist_seed["Q"][k], np.float64)
    log_post = tb.kl_update_log(np.log(pi), Q, kappa)
    tables = vr.increment_tables(maze, pi, Q, hist_seed["V"][k], kappa)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
    replay = np.log(pis[rng.integers(0, k + 1, n_replay)])
    counts, etas = vr.sampled_counts(
        maze, horizon, n_eval, jnp.float32(kappa), jnp.asarray(np.log(pi),
        jnp.float32), jnp.asarray(log_post, jnp.float32), tables,
        jnp.asarray(replay, jnp.float32), key)
    sampled = {name: _state_dist(c) for name, c in counts.items()}
    sampled["buffer"] = _state_dist(hist_seed["buffer"][k])
    etas = {name: [float(x) for x in e] for name, e in etas.items()}
    past = tb.expected_counts(maze, pis, horizon)
    exact = dict(
        post=_state_dist(tb.expected_counts(maze, np.exp(log_post), horizon)),
        buffer=_state_dist(past.sum(0)), on_policy=_state_dist(past[k]),
        **vr.exact_variants(maze, horizon, pi, tables, etas))
    return dict(sampled=sampled, exact=exact, eta=etas)


def tv_to_post(dists: dict) -> dict:
    """name -> TV(dists[name], dists['post']) for each name of
    ``DISTRIBUTIONS`` present, plus ``noise_floor`` = TV(on_policy,
    on_policy_2) when the second on-policy set is there."""
    tv = {k: float(tb.tv_distance(dists[k], dists["post"]))
          for k in DISTRIBUTIONS if k in dists}
    if "on_policy_2" in dists:
        tv["noise_floor"] = float(tb.tv_distance(dists["on_policy"],
                                                 dists["on_policy_2"]))
    return tv


def kappa_sweep(maze, pi, Q, kappas):
    """Exact discounted state-action errors over a range of kappa.

    For each kappa: d_post = d^{pi_k exp(Q / kappa)}, the Theorem 5.2
    prediction d_pred, and d^{pi_k}.  Returns (tv_pred [n], tv_on [n]) with
    tv_pred = TV(d_pred, d_post), tv_on = TV(d^{pi_k}, d_post), float64.
    """
    pi = np.asarray(pi, np.float64)
    Q = np.asarray(Q, np.float64)
    d_on = tb.state_action_visitation(maze, pi)
    tv_pred, tv_on = [], []
    for kappa in kappas:
        d_post = tb.state_action_visitation(maze, tb.kl_update(pi, Q, kappa))
        d_pred = tb.first_order_prediction(maze, pi, Q, kappa)
        tv_pred.append(tb.tv_distance(d_pred, d_post))
        tv_on.append(tb.tv_distance(d_on, d_post))
    return np.array(tv_pred), np.array(tv_on)


def loglog_slope(x, y) -> float:
    """Least-squares slope of log y against log x."""
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])
