"""FoDA adjustment factors as pure functions over per-sample arrays.

Written for NumPy or jax.numpy arrays alike (the array module is taken from
the input), so each ports to a batch of N transitions of the deep-RL code
unchanged: there ``mask`` is all ones and every array is [N].  (The in-batch
scales of Algorithm 1 and of the authors' code are computed per replay batch
in ``variants``.)  In the maze the
arrays are [E, H] step tables of sampled episodes and ``mask`` marks the steps
actually taken.

* ``policy_fit_eta``: a scale that follows the policy's actual change, the
  least-squares slope of the per-step log importance ratio
  log pi_{k+1}(a|s) - log pi_k(a|s) on the per-step increment of Delta;
* ``td_prefix_delta``: the prefix sum of one-step TD errors under the current
  V from stored per-sample scalars;
* ``clipped_factor`` / ``code_factor`` / ``affine_factor``: f from Delta
  and a scale;
* ``episode_prefix_sum``: running sums that restart at episode starts (for
  prefix sums of per-step quantities under the current policy or critic).
"""

from __future__ import annotations

import numpy as np


def _xp(x):
    """The array module (numpy or jax.numpy) of array ``x``."""
    return x.__array_namespace__()


def masked_mean(x, mask):
    """sum(mask * x) / sum(mask): the batch mean over the samples taken."""
    xp = _xp(x)
    return xp.sum(mask * x) / xp.maximum(xp.sum(mask), 1.0)


def policy_fit_eta(log_ratio, increment, mask):
    """eta = sum_i l_i h_i / sum_i h_i^2 over the batch.

    l_i = log pi_{k+1}(a_i|s_i) - log pi_k(a_i|s_i) is the policy's actual
    per-step change on sample i, h_i the per-step increment of Delta on the
    same sample (e.g. the one-step TD error r + gamma (1 - term) V(s') - V(s)).
    For pi_{k+1} ∝ pi_k exp(A / kappa) and h = A this is 1/kappa up to
    O(1/kappa^2); a noisy h shrinks it.  All arrays share one shape.
    Returns a scalar (0 when every h is 0).
    """
    xp = _xp(increment)
    num = xp.sum(mask * log_ratio * increment)
    den = xp.sum(mask * increment * increment)
    return xp.where(den > 0, num / xp.where(den > 0, den, 1.0), 0.0)


def td_prefix_delta(ret, terminated, v_next, v_s0, v_sum, gamma):
    """D_t = sum_{j<=t} (r_j + gamma (1 - term_j) V(s_{j+1}) - V(s_j)).

    From per-sample scalars: ret = C_t = sum_{j<=t} r_j (undiscounted return
    so far in the episode), terminated (bool or 0/1; a true terminal drops
    V(s_{t+1})), v_next = V(s_{t+1}), v_s0 = V(s_0), v_sum = sum_{j=1}^{t}
    V(s_j) (0 at t = 0), gamma the discount:
        D_t = C_t + gamma (1 - term) V(s_{t+1}) - V(s_0) - (1 - gamma) v_sum.
    The paper's Delta~ = C_t + (1 - term) V(s_{t+1}) - V(s_0) equals
    D_t + (1 - gamma) (v_sum + (1 - term) V(s_{t+1})).  Arrays of one shape.
    """
    alive = 1.0 - terminated * 1.0
    return ret + gamma * alive * v_next - v_s0 - (1.0 - gamma) * v_sum


def clipped_factor(delta, eta):
    """f = max(0, 1 + eta * Delta), elementwise."""
    return _xp(delta).maximum(0.0, 1.0 + eta * delta)


def code_factor(delta, eta):
    """f = 1 + eta * max(Delta, 0), elementwise (the authors' code)."""
    return 1.0 + eta * _xp(delta).maximum(delta, 0.0)


def policy_fit_affine(log_ratio, increment, mask):
    """(eta, b): least squares l_i ≈ eta h_i + b over the batch.

    Like ``policy_fit_eta`` with an intercept: b absorbs a per-step drift of
    the increment that the policy change does not share (e.g. the mean TD
    error of a V that is not the current policy's value).  The adjusted
    Delta is then the prefix sum of the fitted log-ratio eta h_j + b, i.e.
    eta Delta_t + b (t + 1) (``affine_factor``).  Returns two scalars
    (eta = 0, b = mean l when h has no spread).
    """
    xp = _xp(increment)
    n = xp.maximum(xp.sum(mask), 1.0)
    h_mean = xp.sum(mask * increment) / n
    l_mean = xp.sum(mask * log_ratio) / n
    cov = xp.sum(mask * (increment - h_mean) * (log_ratio - l_mean))
    var = xp.sum(mask * (increment - h_mean) ** 2)
    eta = xp.where(var > 0, cov / xp.where(var > 0, var, 1.0), 0.0)
    return eta, l_mean - eta * h_mean


def affine_factor(delta, step, eta, b):
    """f = max(0, 1 + eta * Delta_t + b * (t + 1)); step = t, the index of the
    sample inside its episode (0 at the first step)."""
    return _xp(delta).maximum(0.0, 1.0 + eta * delta + b * (step + 1.0))


def episode_prefix_sum(x, episode_start):
    """Running sums of ``x`` that restart at every episode start.

    x: [N] per-transition values in collection order; episode_start: [N]
    bool, True at the first transition of each episode (x's first entry must
    start one).  Returns [N], y_i = sum of x_j from the start of i's episode
    through j = i.  NumPy (``np.maximum.accumulate``); the jax.numpy port
    replaces it by ``jax.lax.cummax``.
    """
    x = np.asarray(x)
    total = np.cumsum(x)
    first = np.maximum.accumulate(
        np.where(episode_start, np.arange(x.shape[0]), 0))
    return total - total[first] + x[first]


def log_ratio_factor(log_ratio, episode_start):
    """The prefix log-ratio weight f_t = max(0, 1 + L_t) over a buffer.

    log_ratio: [N] per-transition log pi_{k+1}(a|s) - log pi_k(a|s) in
    collection order; episode_start: [N] bool (see ``episode_prefix_sum``).
    L_t = sum_{j<=t} log_ratio_j over the steps of the transition's own
    episode up to and including it: the first-order term of the
    per-decision importance weight prod_{j<=t} pi_{k+1}(a_j|s_j) /
    pi_k(a_j|s_j).  Returns [N].
    """
    return clipped_factor(episode_prefix_sum(log_ratio, episode_start), 1.0)
