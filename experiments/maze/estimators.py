"""Estimators of FoDA's Delta as prefix sums of a per-transition increment.

Every Delta the maze study compares is a running sum along an episode,

    Delta_t = sum_{j<=t} h(s_j, a_j, s_{j+1}),

of an increment table ``h`` [S, A, S + 1] (column S is the terminal exit):

* ``advantage``:  h = A_k(s, a), the exact cumulative advantage of Eq. 10;
* ``telescoped``: h = r + V(s') - V(s), which sums to the paper's practical
  Delta~_t = C_t + V(s_{t+1}) - V(s_0) (Algorithm 1, V(exit) = 0);
* ``td``:         h = r + gamma V(s') - V(s), the one-step TD error under V;
  its prefix sum is D_t = Delta~_t - (1 - gamma) sum_{j=1}^{t+1} V(s_j).

``increment_masses`` gives the exact per-timestep masses of any such Delta
(float64 NumPy); ``trajectory_sums`` evaluates it on sampled episodes (JAX).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from experiments.maze import tabular as tb


def _values_ext(V):
    """[S] -> [S + 1] state values with V(exit) = 0 appended."""
    xp = tb._xp(V)
    return xp.concatenate([V, xp.zeros((1,), V.dtype)])


def reward_table(maze: tb.Maze) -> np.ndarray:
    """[S, A, S + 1] float64 reward r(s, a, s'): exit_reward into the exit,
    step_penalty otherwise."""
    r = np.full(maze.trans_ext().shape, maze.step_penalty)
    r[..., -1] = maze.exit_reward
    return r


def advantage_increment(maze: tb.Maze, A) -> np.ndarray:
    """[S, A, S + 1] increment h = A(s, a) (no dependence on s'); A [S, A]."""
    A = np.asarray(A, np.float64)
    return np.broadcast_to(A[..., None], maze.trans_ext().shape).copy()


def value_increment(maze: tb.Maze, V, discount: float) -> np.ndarray:
    """[S, A, S + 1] increment h = r(s, a, s') + discount * V(s') - V(s).

    discount = 1 telescopes to the paper's Delta~; discount = gamma is the
    one-step TD error.  V: [S] state values (the exit's value is 0).
    """
    V = np.asarray(V, np.float64)
    return (reward_table(maze) + discount * _values_ext(V)[None, None, :]
            - V[:, None, None])


def increment_masses(maze: tb.Maze, pi, h, horizon: int):
    """Exact masses of Delta_t = sum_{j<=t} h(s_j, a_j, s_{j+1}), t < horizon.

    Returns (d_t, m_t), both [horizon, S, A] float64:
      d_t(s, a) = P(s_t = s, a_t = a, alive at t),
      m_t(s, a) = E[1{s_t = s, a_t = a} Delta_t].
    With K_t = sum_{j<t} h_j (a function of the path up to s_t) and
    n_t(s) = E[1{s_t = s} K_t]:  m_t = pi * n_t + d_t * g, where
    g(s, a) = sum_s' P(s'|s, a) h(s, a, s') is the mean increment, and
    n_{t+1}(s') = sum_{s,a} P(s'|s, a) (pi(a|s) n_t(s) + d_t(s, a) h(s, a, s')).
    For h = A(s, a) this is ``tabular.timestep_masses``.
    """
    pi = np.asarray(pi, np.float64)
    h = np.asarray(h, np.float64)
    g = np.einsum("sat,sat->sa", maze.trans_ext(), h)
    h_next = h[..., :-1]  # into a transient state: the episode goes on
    rho = maze.mu0.copy()
    n = np.zeros(maze.n_states)
    ds, ms = [], []
    for _ in range(horizon):
        d = rho[:, None] * pi
        ds.append(d)
        ms.append(pi * n[:, None] + d * g)
        n = (np.einsum("sa,sat->t", pi * n[:, None], maze.P)
             + np.einsum("sa,sat,sat->t", d, maze.P, h_next))
        rho = np.einsum("sa,sat->t", d, maze.P)
    return np.stack(ds), np.stack(ms)


def trajectory_sums(traj: tb.Trajectories, h):
    """[E, H] Delta_t = sum_{j<=t} h(s_j, a_j, s_{j+1}) on sampled episodes.

    traj: ``tabular.Trajectories`` [E, H]; h: [S, A, S + 1] increment table
    (``next_states == S`` is the exit).  Steps after the episode ended add 0.
    """
    inc = jnp.asarray(h)[traj.states, traj.actions, traj.next_states]
    return jnp.cumsum(inc * traj.alive, axis=1)


def log_ratio(log_pi, log_pi_next, traj: tb.Trajectories):
    """[E, H] log pi_{k+1}(a_t|s_t) - log pi_k(a_t|s_t) on sampled steps
    (0 after the episode ended); log_pi, log_pi_next: [S, A]."""
    diff = jnp.asarray(log_pi_next) - jnp.asarray(log_pi)
    return diff[traj.states, traj.actions] * traj.alive
