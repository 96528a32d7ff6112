"""Figure 4 distributions and the exact kappa sweep (Theorem 5.2).

At a snapshot (pi_k, Q_k, replay buffer) of a learner's run, the post-update
policy is the pseudo-update of Eq. 7/8, pi_{k+1} = pi_k exp(Q_k / kappa), and
every training distribution is compared with its state visitation d_post.
Visitation here is "by counting": the share of all steps (within the time
limit H) spent in each state, as a uniform replay sampler would see it.  The
exact counterparts replace counts by expected counts sum_{t<H} d_t.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from experiments.maze import tabular as tb

# Distributions compared with d_post, in table order.
DISTRIBUTIONS = ("buffer", "on_policy", "foda", "foda_paper_eta",
                 "foda_practical")


def _state_dist(counts_sa) -> np.ndarray:
    """[S, A] (weighted) step counts -> [S] float64 normalised state shares."""
    return tb.normalise(np.asarray(counts_sa, np.float64).sum(-1))


def sampled_distributions(maze, horizon, kappa, log_pi, Q, buffer, key,
                          n_eval):
    """State distributions by counting from rollouts.

    Args: log_pi, Q [S, A] (pi_k, Q_k), buffer [S, A] step counts, a key,
    n_eval episodes per rollout set.  Returns dict name -> [S] float64 with
    ``post`` (rollouts of pi_{k+1}), ``on_policy_2`` (a second, independent
    set of pi_k rollouts: TV(on_policy, on_policy_2) is the sampling-noise
    floor) and every name in ``DISTRIBUTIONS``;
    the FoDA variants reweight the pi_k rollouts:
      foda:           max(0, 1 + delta / kappa), delta = sum_{i<=t} A_k;
      foda_paper_eta: max(0, 1 + (1 - gamma) / kappa * delta) (Eq. 10 literal);
      foda_practical: max(0, 1 + delta~ / kappa), delta~ = C_t + V_k(s_{t+1})
                      - V_k(s_0), V_k = E_{pi_k} Q_k (Algorithm 1).
    """
    counts = _sampled_counts(maze, horizon, n_eval, jnp.float32(kappa),
                             jnp.asarray(log_pi, jnp.float32),
                             jnp.asarray(Q, jnp.float32), key)
    dists = {name: _state_dist(c) for name, c in counts.items()}
    dists["buffer"] = _state_dist(buffer)
    return dists


@functools.partial(jax.jit, static_argnames=("maze", "horizon", "n_eval"))
def _sampled_counts(maze, horizon, n_eval, kappa, log_pi, Q, key):
    """The jitted rollouts and (weighted) [S, A] counts of
    ``sampled_distributions``; returns dict name -> counts."""
    n_s, n_a = Q.shape
    log_post = tb.kl_update_log(log_pi, Q, kappa)

    def roll(k, lp):
        return tb.rollout(k, maze.trans_ext(), lp, maze.start, n_eval, horizon)

    # One vmapped rollout (a single compiled scan) for the three sets.
    sets = jax.vmap(roll)(jax.random.split(key, 3),
                          jnp.stack([log_pi, log_pi, log_post]))
    on, on2, post = (jax.tree.map(lambda x, i=i: x[i], sets)
                     for i in range(3))
    pi = jnp.exp(log_pi)
    delta = tb.trajectory_delta(on, tb.advantage(Q, pi))
    delta_prac = tb.practical_delta(on, maze.R, tb.state_values(Q, pi))
    eta = (1 - maze.gamma) / kappa

    def counts(traj, w=None):
        return tb.visitation_counts(traj, n_s, n_a, w)

    return dict(
        post=counts(post), on_policy_2=counts(on2), on_policy=counts(on),
        foda=counts(on, tb.foda_weights(delta, kappa)),
        foda_paper_eta=counts(on, tb.foda_weights(delta, kappa, eta=eta)),
        foda_practical=counts(on, tb.foda_weights(delta_prac, kappa)))


def exact_distributions(maze, horizon, kappa, log_pi_hist, Q, k,
                        n_episodes_hist=None):
    """Exact (expected-count) counterparts of ``sampled_distributions``.

    Args: log_pi_hist [K, S, A] the run's policies pi_0 .. pi_{K-1}; Q [S, A]
    is Q_k; k the snapshot iteration; n_episodes_hist [K] optional episode
    counts per iteration (default equal).  The buffer is the mixture of
    pi_0 .. pi_k's expected step counts; FoDA is the first-order prediction
    sum_{t<H} (d_t + m_t / kappa) (clipped at 0, normalised); there is no
    exact analogue of the sampled ``foda_practical``.  Returns dict name ->
    [S] float64 with ``post`` and the names of ``DISTRIBUTIONS`` but that one.
    """
    pis = np.exp(np.asarray(log_pi_hist, np.float64))
    pis /= pis.sum(-1, keepdims=True)
    pi, Q = pis[k], np.asarray(Q, np.float64)
    A = tb.advantage(Q, pi)
    d_t, m_t = tb.timestep_masses(maze, pi, A, horizon)
    post = tb.expected_counts(maze, tb.kl_update(pi, Q, kappa), horizon)
    n_ep = (np.ones(k + 1) if n_episodes_hist is None
            else n_episodes_hist[:k + 1])
    past = tb.expected_counts(maze, pis[:k + 1], horizon)
    buffer = np.einsum("j,jsa->sa", np.asarray(n_ep, np.float64), past)
    ones = np.ones(horizon)

    def clipped(x):
        return _state_dist(np.maximum(x, 0.0))

    return dict(
        post=_state_dist(post), buffer=_state_dist(buffer),
        on_policy=_state_dist(d_t.sum(0)),
        foda=clipped(tb.time_weighted_prediction(d_t, m_t, ones, kappa)),
        foda_paper_eta=clipped(tb.time_weighted_prediction(
            d_t, m_t, ones, kappa / (1 - maze.gamma))))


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
