"""Tabular tools for the Maze MDP of the FoDA paper (Sections 4.1, 5.1, 6.1).

Everything here works on small tables:

* ``S`` transient (non-terminal) states, ``A = 4`` actions (up, down, left,
  right).  The exit cell is terminal and is *not* one of the ``S`` states:
  entering it ends the episode, so ``P[s, a, :]`` sums to ``1 - term[s, a]``.
* Exact quantities (visitation distributions, ``Q^pi``, the first-order
  prediction of Theorem 5.2) are computed in float64 NumPy by linear algebra.
* Sampling (Monte-Carlo rollouts, visitation counts, the FoDA weights) is in
  JAX: ``jax.vmap`` over episodes and ``jax.lax.scan`` over time.  Random keys
  always come from the caller.
* Small helpers that both sides need (``kl_update_log``, ``advantage``,
  ``bellman_target``, ``weighted_bellman_regression``, ``tv_distance``) accept
  NumPy or JAX arrays and return the same kind.

Notation follows the paper: ``kappa`` is the KL-regularisation coefficient of
the policy update (Eq. 8), ``eta = (1 - gamma) / kappa`` (Theorem 5.2),
``delta`` the cumulative advantage along a trajectory, ``d_post`` the
visitation distribution of the post-update policy.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

# The maze of docs/maze.md: 8x8, "S" start (top-left), "E" exit
# (bottom-right), "#" wall, "." free.  Shortest path: 14 steps.
DEFAULT_LAYOUT = (
    "S...#...",
    ".##.#.#.",
    ".#....#.",
    "...##.#.",
    "##.#....",
    "...#.##.",
    ".###.#..",
    ".....#.E",
)

# (row, column) displacement of the four actions.
ACTIONS = ((-1, 0), (1, 0), (0, -1), (0, 1))
ACTION_NAMES = ("up", "down", "left", "right")


def _xp(x):
    """The array module (numpy or jax.numpy) that array ``x`` belongs to."""
    return x.__array_namespace__()


@dataclasses.dataclass(frozen=True, eq=False)
class Maze:
    """A grid maze MDP with a terminal exit.

    Attributes:
      layout: the rows of the grid ("S", "E", "#", ".").
      cells: [S, 2] int, (row, column) of each transient state.
      exit_cell: (row, column) of the terminal exit.
      start: index of the start state.
      P: [S, A, S] float64, P[s, a, s'] over transient states (sub-stochastic).
      term: [S, A] float64, probability that (s, a) enters the exit.
      R: [S, A] float64, expected reward of (s, a).
      mu0: [S] float64, initial state distribution (all mass on ``start``).
      gamma: discount factor.
      step_penalty, exit_reward, slip: the parameters ``make_maze`` used.
    """

    layout: tuple
    cells: np.ndarray
    exit_cell: tuple
    start: int
    P: np.ndarray
    term: np.ndarray
    R: np.ndarray
    mu0: np.ndarray
    gamma: float
    step_penalty: float
    exit_reward: float
    slip: float

    @property
    def n_states(self) -> int:
        """S, the number of transient states."""
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        """A, the number of actions (4)."""
        return self.P.shape[1]

    @property
    def shape(self) -> tuple:
        """(rows, columns) of the grid."""
        return (len(self.layout), len(self.layout[0]))

    def trans_ext(self) -> np.ndarray:
        """[S, A, S + 1] float64 next-state probabilities; column S = exit."""
        return np.concatenate([self.P, self.term[..., None]], axis=-1)


def _parse_layout(layout):
    """Free cells, start and exit of a layout; raises on a malformed grid."""
    rows = len(layout)
    cols = len(layout[0])
    if any(len(r) != cols for r in layout):
        raise ValueError("all layout rows must have the same length")
    free, start, exit_cell = [], None, None
    for i, row in enumerate(layout):
        for j, ch in enumerate(row):
            if ch not in "SE#.":
                raise ValueError(f"bad layout character {ch!r}")
            if ch == "E":
                exit_cell = (i, j)
            elif ch != "#":
                free.append((i, j))
                if ch == "S":
                    start = len(free) - 1
    if start is None or exit_cell is None:
        raise ValueError("layout needs one 'S' and one 'E'")
    return free, start, exit_cell, (rows, cols)


def make_maze(layout=DEFAULT_LAYOUT, step_penalty=-0.1, exit_reward=1.0,
              gamma=0.95, slip=0.0) -> Maze:
    """Builds the maze MDP.

    A move into a wall or off the grid leaves the agent in place.  Every step
    costs ``step_penalty``; the step that enters the exit earns
    ``exit_reward`` instead and ends the episode.  With ``slip > 0`` the chosen
    action is replaced by a uniformly random one with probability ``slip``
    (``R`` is then the expected reward).  Returns a ``Maze``.
    """
    free, start, exit_cell, (rows, cols) = _parse_layout(layout)
    index = {c: k for k, c in enumerate(free)}
    n_s, n_a = len(free), len(ACTIONS)
    P_det = np.zeros((n_s, n_a, n_s))
    term_det = np.zeros((n_s, n_a))
    for s, (i, j) in enumerate(free):
        for a, (di, dj) in enumerate(ACTIONS):
            ni, nj = i + di, j + dj
            inside = 0 <= ni < rows and 0 <= nj < cols
            if inside and (ni, nj) == exit_cell:
                term_det[s, a] = 1.0
            elif inside and layout[ni][nj] != "#":
                P_det[s, a, index[(ni, nj)]] = 1.0
            else:
                P_det[s, a, s] = 1.0
    P = (1 - slip) * P_det + slip * P_det.mean(axis=1, keepdims=True)
    term = (1 - slip) * term_det + slip * term_det.mean(axis=1, keepdims=True)
    R = step_penalty * (1 - term) + exit_reward * term
    mu0 = np.zeros(n_s)
    mu0[start] = 1.0
    return Maze(tuple(layout), np.array(free), exit_cell, start, P, term, R,
                mu0, float(gamma), float(step_penalty), float(exit_reward),
                float(slip))


def grid_values(maze: Maze, v) -> np.ndarray:
    """[rows, cols] float64 image of a per-state vector ``v`` [S]; NaN on walls
    and on the exit (which is terminal and never visited as a state)."""
    img = np.full(maze.shape, np.nan)
    v = np.asarray(v, dtype=np.float64)
    img[maze.cells[:, 0], maze.cells[:, 1]] = v
    return img


def shortest_path_length(maze: Maze) -> int:
    """Steps of the shortest start-to-exit path (deterministic moves)."""
    dist = np.full(maze.n_states, np.inf)
    dist[maze.start] = 0
    frontier = [maze.start]
    while frontier:
        nxt = []
        for s in frontier:
            if (maze.term[s] > 0).any():
                return int(dist[s]) + 1
            for s2 in np.nonzero(maze.P[s].sum(0))[0]:
                if dist[s2] == np.inf:
                    dist[s2] = dist[s] + 1
                    nxt.append(s2)
        frontier = nxt
    raise ValueError("the exit is unreachable")


# ----------------------------------------------------------------------------
# Helpers shared by the exact (NumPy) and sampled (JAX) sides.

def uniform_policy(maze: Maze) -> np.ndarray:
    """[S, A] float64, the uniform random policy."""
    return np.full((maze.n_states, maze.n_actions), 1.0 / maze.n_actions)


def log_softmax(x):
    """Log-softmax over the last axis, for NumPy or JAX arrays."""
    xp = _xp(x)
    z = x - xp.max(x, axis=-1, keepdims=True)
    return z - xp.log(xp.sum(xp.exp(z), axis=-1, keepdims=True))


def kl_update_log(log_pi, Q, kappa):
    """The KL-regularised update of Eq. 8 in log space.

    log pi_{k+1}(a|s) = log pi_k(a|s) + Q(s, a) / kappa - log Z(s).
    Args: log_pi [S, A], Q [S, A], kappa > 0.  Returns log pi_{k+1} [S, A].
    """
    return log_softmax(log_pi + Q / kappa)


def kl_update(pi, Q, kappa):
    """pi_{k+1} proportional to pi_k exp(Q / kappa) (Eq. 8); [S, A] each."""
    xp = _xp(pi)
    return xp.exp(kl_update_log(xp.log(pi), Q, kappa))


def state_values(Q, pi):
    """V(s) = sum_a pi(a|s) Q(s, a); Q, pi [S, A] -> [S]."""
    return (pi * Q).sum(axis=-1)


def advantage(Q, pi):
    """A(s, a) = Q(s, a) - E_{a'~pi(.|s)} Q(s, a'); Q, pi [S, A] -> [S, A]."""
    return Q - state_values(Q, pi)[..., None]


def bellman_target(P, R, gamma, Q, pi):
    """(B^pi Q)(s, a) = R(s, a) + gamma sum_s' P(s'|s, a) V_Q(s').

    P [S, A, S] (sub-stochastic: the exit contributes no bootstrap), R [S, A],
    Q, pi [S, A].  Returns [S, A].
    """
    return R + gamma * (P @ state_values(Q, pi))


def weighted_bellman_regression(P, R, gamma, Q, pi, d, n_sweeps=1,
                                n_updates=None, lr=0.5):
    """Fits Q to B^pi Q under the training distribution d (Eq. 1).

    Each sweep forms the target y = B^pi Q (with the Q of the sweep's start),
    then runs ``n_updates`` stochastic-gradient steps of size ``lr`` on
    E_{(s,a)~d} (Q(s,a) - y(s,a))^2 over a tabular Q, with the number of times
    (s, a) is drawn replaced by its expectation n_updates * d(s, a):
        Q <- y + (1 - lr) ** (n_updates * d) * (Q - y).
    ``n_updates=None`` (or inf) is the exact weighted least-squares solution:
    Q = y on the support of d, unchanged elsewhere.  A finite budget makes the
    fit depend on how much mass d puts on each pair, not only on its support.

    Args: P [S, A, S]; R, Q, pi, d [S, A] (d normalised to sum 1 or not: only
    n_updates * d matters).  Returns the fitted Q [S, A].
    """
    xp = _xp(Q)
    n_updates = float("inf") if n_updates is None else n_updates
    expected_draws = xp.where(d > 0, n_updates, 0.0) * d
    keep = (1.0 - lr) ** expected_draws
    for _ in range(n_sweeps):
        y = bellman_target(P, R, gamma, Q, pi)
        Q = y + keep * (Q - y)
    return Q


def td_value_fit(P, R, gamma, V, counts, n_updates=None, lr=0.5):
    """One sweep of TD(0) for a state-value table on replay samples.

    The target of a sample (s, a, s') is r + gamma V(s') (the exit: r only),
    with V of the sweep's start (a frozen target copy); its expectation given
    (s, a) is y(s, a) = R(s, a) + gamma sum_s' P(s'|s, a) V(s').  ``counts``
    [S, A] are the buffer's step counts: samples of s carry the buffer's own
    actions, so V(s) is pulled towards the buffer-weighted mean target
    ybar(s) = sum_a counts(s, a) y(s, a) / counts(s) (the value of the
    buffer's behaviour mixture, as TD(0) on replay samples learns, with no
    importance correction).  As in ``weighted_bellman_regression`` the
    ``n_updates`` stochastic-gradient steps of size ``lr`` are replaced by
    their expected draws n_updates * d(s), d = counts / sum(counts):
        V <- ybar + (1 - lr) ** (n_updates * d(s)) * (V - ybar).
    Args: P [S, A, S], R [S, A], V [S], counts [S, A].  Returns V [S].
    """
    xp = _xp(V)
    n_updates = float("inf") if n_updates is None else n_updates
    y = R + gamma * (P @ V)
    n_s = counts.sum(-1)
    ybar = (counts * y).sum(-1) / xp.where(n_s > 0, n_s, 1.0)
    d = normalise(n_s)
    keep = (1.0 - lr) ** (xp.where(d > 0, n_updates, 0.0) * d)
    return ybar + keep * (V - ybar)


def normalise(p):
    """p / sum(p) (NumPy or JAX); an all-zero p is returned unchanged."""
    xp = _xp(p)
    total = xp.sum(p)
    return p / xp.where(total > 0, total, 1.0)


def tv_distance(p, q):
    """Total variation 0.5 * sum |p - q| over all entries (NumPy or JAX)."""
    xp = _xp(p)
    return 0.5 * xp.sum(xp.abs(p - q))


# ----------------------------------------------------------------------------
# Exact quantities (float64 NumPy linear algebra).

def _solve(M, b) -> np.ndarray:
    """x with M x = b, by sparse LU (M is a sparse (I - gamma T)); single-
    threaded, unlike a dense LAPACK solve on a busy machine."""
    return scipy.sparse.linalg.spsolve(scipy.sparse.csc_array(M), b)


def state_action_transition(maze: Maze, pi) -> np.ndarray:
    """[S*A, S*A] float64, T[(s,a), (s',a')] = P(s'|s, a) pi(a'|s')."""
    pi = np.asarray(pi, dtype=np.float64)
    n = maze.n_states * maze.n_actions
    return (maze.P[:, :, :, None] * pi[None, None]).reshape(n, n)


def state_transition(maze: Maze, pi) -> np.ndarray:
    """[S, S] float64, P_pi[s, s'] = sum_a pi(a|s) P(s'|s, a)."""
    return np.einsum("sa,sat->st", np.asarray(pi, np.float64), maze.P)


def state_visitation(maze: Maze, pi) -> np.ndarray:
    """[S] float64, rho^pi = (1 - gamma) mu0^T (I - gamma P_pi)^{-1}.

    Sub-normalised: its total is 1 - E[gamma^T_exit], since the exit is
    terminal and not counted.
    """
    g = maze.gamma
    M = np.eye(maze.n_states) - g * state_transition(maze, pi)
    return (1 - g) * _solve(M.T, maze.mu0)


def _resolvent_left(maze: Maze, pi, x) -> np.ndarray:
    """x^T (I - gamma T_pi)^{-1} for x [S, A]; returns [S, A] float64."""
    n = maze.n_states * maze.n_actions
    M = np.eye(n) - maze.gamma * state_action_transition(maze, pi)
    return _solve(M.T, np.asarray(x, np.float64).ravel()).reshape(
        maze.n_states, maze.n_actions)


def state_action_visitation(maze: Maze, pi) -> np.ndarray:
    """[S, A] float64, d^pi(s, a) = (1 - gamma) sum_t gamma^t P(s_t=s, a_t=a).

    Computed as (1 - gamma) d_0^T (I - gamma T_pi)^{-1} with d_0 = mu0 * pi;
    its state marginal is ``state_visitation``.
    """
    d0 = maze.mu0[:, None] * np.asarray(pi, np.float64)
    return (1 - maze.gamma) * _resolvent_left(maze, pi, d0)


def q_values(maze: Maze, pi) -> np.ndarray:
    """[S, A] float64, Q^pi solving Q = R + gamma T_pi Q (exit: value 0)."""
    n = maze.n_states * maze.n_actions
    M = np.eye(n) - maze.gamma * state_action_transition(maze, pi)
    return _solve(M, maze.R.ravel()).reshape(maze.R.shape)


def discounted_advantage_mass(maze: Maze, pi, A) -> np.ndarray:
    """[S, A] float64, M = sum_t gamma^t m_t in closed form.

    m_t(s, a) = E[1{s_t=s, a_t=a} sum_{i<=t} A(s_i, a_i)] obeys
    m_{t+1} = m_t T + d_{t+1} * A, hence M (I - gamma T) = D * A with
    D = sum_t gamma^t d_t, i.e. M = (D * A)^T (I - gamma T)^{-1}.
    """
    D = state_action_visitation(maze, pi) / (1 - maze.gamma)
    return _resolvent_left(maze, pi, D * np.asarray(A, np.float64))


def first_order_prediction(maze: Maze, pi, Q, kappa) -> np.ndarray:
    """[S, A] float64, Theorem 5.2's first-order d^{pi_{k+1}} for Eq. 8.

    d_pred = d^{pi_k} + eta sum_t gamma^t m_t = (1 - gamma) sum_t gamma^t
    d_t (1 + E[sum_{i<=t} A_k | s_t, a_t] / kappa), with eta = (1-gamma)/kappa
    and A_k = Q - E_{pi_k} Q.  (Eq. 9's second line drops the (1 - gamma) of
    d^{pi_k}; the first line, used here, is the consistent one.)
    """
    eta = (1 - maze.gamma) / kappa
    pi, Q = np.asarray(pi, np.float64), np.asarray(Q, np.float64)
    M = discounted_advantage_mass(maze, pi, advantage(Q, pi))
    return state_action_visitation(maze, pi) + eta * M


def timestep_masses(maze: Maze, pi, A, horizon: int):
    """Per-timestep masses by forward recursion, t = 0 .. horizon - 1.

    Returns (d_t, m_t), both [horizon, S, A] float64:
      d_t(s, a) = P(s_t = s, a_t = a, episode alive at t),
      m_t(s, a) = E[1{s_t = s, a_t = a} sum_{i<=t} A(s_i, a_i)].
    d_{t+1} = pi * (d_t . P),  m_{t+1} = pi * (m_t . P) + d_{t+1} * A.
    """
    pi = np.asarray(pi, np.float64)
    A = np.asarray(A, np.float64)
    d = maze.mu0[:, None] * pi
    m = d * A
    ds, ms = [], []
    for _ in range(horizon):
        ds.append(d)
        ms.append(m)
        d = pi * np.einsum("sa,sat->t", d, maze.P)[:, None]
        m = pi * np.einsum("sa,sat->t", m, maze.P)[:, None] + d * A
    return np.stack(ds), np.stack(ms)


def time_weighted_prediction(d_t, m_t, weights, kappa) -> np.ndarray:
    """[S, A], sum_t w_t (d_t + m_t / kappa): the first-order post-update mass
    for any time weighting w [T] (w_t = (1-gamma) gamma^t gives Theorem 5.2;
    w_t = 1 gives expected step counts within a time limit)."""
    w = np.asarray(weights, np.float64)[:, None, None]
    return (w * (d_t + m_t / kappa)).sum(0)


def discount_weights(horizon: int, gamma: float) -> np.ndarray:
    """[horizon] float64, w_t = (1 - gamma) gamma^t."""
    return (1 - gamma) * gamma ** np.arange(horizon)


def expected_return(maze: Maze, pi, horizon: int, discounted=False) -> float:
    """Exact expected return of pi from mu0 over at most ``horizon`` steps
    (undiscounted episode return by default, as the learning curves report)."""
    pi = np.asarray(pi, np.float64)
    d_t, _ = timestep_masses(maze, pi, np.zeros_like(pi), horizon)
    w = maze.gamma ** np.arange(horizon) if discounted else np.ones(horizon)
    return float(np.einsum("t,tsa,sa->", w, d_t, maze.R))


def expected_counts(maze: Maze, pis, horizon: int) -> np.ndarray:
    """Expected step counts within a time limit, batched over policies.

    pis [..., S, A] -> [..., S, A] float64, sum_{t<horizon} P(s_t=s, a_t=a,
    alive at t): what counting the steps of one episode gives on average.
    """
    pis = np.asarray(pis, np.float64)
    batch = pis.shape[:-2]
    pis = pis.reshape((-1,) + pis.shape[-2:])
    n_sa = maze.n_states * maze.n_actions
    # Sparse P^T: tiny dense products through a multi-threaded BLAS are slow
    # on a busy 2-core machine; sparse products are single-threaded.
    P_T = scipy.sparse.csr_array(maze.P.reshape(n_sa, maze.n_states).T)
    rho = np.broadcast_to(maze.mu0, (pis.shape[0], maze.n_states)).copy()
    total = np.zeros((pis.shape[0], n_sa))
    for _ in range(horizon):
        d = (rho[:, :, None] * pis).reshape(-1, n_sa)
        total += d
        rho = (P_T @ d.T).T
    return total.reshape(batch + (maze.n_states, maze.n_actions))


def expected_returns(maze: Maze, pis, horizon: int) -> np.ndarray:
    """Batched ``expected_return``: pis [..., S, A] -> [...] float64 exact
    expected undiscounted returns within ``horizon`` steps."""
    return (expected_counts(maze, pis, horizon) * maze.R).sum((-2, -1))


# ----------------------------------------------------------------------------
# Monte-Carlo rollouts (JAX).

class Trajectories(NamedTuple):
    """A batch of E episodes cut at a time limit H.

    states, actions, next_states: [E, H] int32 (next_states == S is the exit);
    alive: [E, H] bool, True where step t was taken (before termination).
    """

    states: jax.Array
    actions: jax.Array
    next_states: jax.Array
    alive: jax.Array


def _inverse_cdf(cdf, u):
    """Index of the first entry of the cumulative distribution ``cdf`` [n]
    exceeding ``u`` in [0, 1): a draw from the distribution (clamped to n-1
    against round-off)."""
    return jnp.minimum(jnp.sum(cdf <= u), cdf.shape[-1] - 1)


def _episode(key, cdf_trans, cdf_pi, start, horizon):
    """One episode: lax.scan over ``horizon`` steps; see ``rollout``."""
    exit_index = cdf_pi.shape[0]
    u = jax.random.uniform(key, (horizon, 2))

    def step(carry, u_t):
        s, alive = carry
        a = _inverse_cdf(cdf_pi[s], u_t[0])
        s_next = _inverse_cdf(cdf_trans[s, a], u_t[1])
        done = s_next == exit_index
        new = (jnp.where(done, s, s_next), alive & ~done)
        return new, (s, a, s_next, alive)

    init = (jnp.asarray(start, jnp.int32), jnp.asarray(True))
    _, out = jax.lax.scan(step, init, u)
    return out


def rollout(key, trans_ext, log_pi, start, n_episodes: int, horizon: int):
    """Samples ``n_episodes`` episodes of the policy exp(log_pi).

    Args:
      key: a jax.random key (from the caller).
      trans_ext: [S, A, S + 1] next-state probabilities, column S = exit
        (``Maze.trans_ext()``).
      log_pi: [S, A] log-policy.
      start: start state index.
      n_episodes, horizon: E and the time limit H (static).
    Returns ``Trajectories`` with [E, H] fields.  Steps after the exit is
    entered have alive=False (their states repeat the last state).  Actions
    and next states are drawn by inverse-CDF sampling from one uniform each.
    """
    cdf_trans = jnp.cumsum(jnp.asarray(trans_ext, jnp.float32), axis=-1)
    cdf_pi = jnp.cumsum(jax.nn.softmax(jnp.asarray(log_pi, jnp.float32)), -1)
    keys = jax.random.split(key, n_episodes)
    run = jax.vmap(_episode, in_axes=(0, None, None, None, None))
    s, a, s2, alive = run(keys, cdf_trans, cdf_pi, start, horizon)
    return Trajectories(s.astype(jnp.int32), a.astype(jnp.int32),
                        s2.astype(jnp.int32), alive)


rollout = jax.jit(rollout, static_argnames=("n_episodes", "horizon"))


def visitation_counts(traj: Trajectories, n_states: int, n_actions: int,
                      weights=None):
    """[S, A] float32, sum over episodes and alive steps of weights[e, t].

    weights: optional [E, H] (or broadcastable, e.g. [H] discount weights);
    default 1, i.e. plain step counts as a uniform replay sampler sees them.
    """
    w = traj.alive.astype(jnp.float32)
    if weights is not None:
        w = w * jnp.broadcast_to(weights, w.shape)
    idx = traj.states * n_actions + traj.actions
    flat = jnp.zeros(n_states * n_actions, jnp.float32)
    return flat.at[idx.ravel()].add(w.ravel()).reshape(n_states, n_actions)


def trajectory_delta(traj: Trajectories, A):
    """[E, H], delta_t = sum_{i<=t} A(s_i, a_i) along each sampled episode
    (the exact-advantage form of Delta in Eq. 10).  A: [S, A]."""
    adv = jnp.asarray(A)[traj.states, traj.actions] * traj.alive
    return jnp.cumsum(adv, axis=1)


def practical_delta(traj: Trajectories, R, V):
    """[E, H], the paper's practical form (Algorithm 1):
    delta_t = sum_{j<=t} r_j + V(s_{t+1}) - V(s_0), V(exit) = 0.
    R: [S, A] rewards, V: [S] state values."""
    R, V = jnp.asarray(R), jnp.asarray(V)
    c = jnp.cumsum(R[traj.states, traj.actions] * traj.alive, axis=1)
    n_s = V.shape[0]
    at_exit = traj.next_states == n_s
    v_next = jnp.where(at_exit, 0.0, V[jnp.minimum(traj.next_states, n_s - 1)])
    return c + v_next - V[traj.states[:, :1]]


def foda_weights(delta, kappa, eta=None):
    """FoDA reweighting max(0, 1 + eta * delta), elementwise on ``delta``.

    By default eta = 1 / kappa: the factor Theorem 5.2 implies for samples
    drawn from the (discounted or step-count) on-policy distribution.  Pass
    ``eta`` to use another coefficient, e.g. the paper's literal
    eta = (1 - gamma) / kappa of Eq. 10.
    """
    xp = _xp(delta)
    coef = 1.0 / kappa if eta is None else eta
    return xp.maximum(0.0, 1.0 + coef * delta)
