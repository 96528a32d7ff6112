"""Tests of the tabular Maze MDP tools and the maze experiment (CPU, < 60 s).

Tolerances:
* exact vs Monte-Carlo discounted visitation: TV < 0.02 with 10000 episodes
  of 150 steps (observed: about 0.006 for state-action pairs);
* Theorem 5.2: the first-order error falls at least like kappa^-1.8 and the
  on-policy error like kappa^-1 (slope within 0.2 of -1);
* the prediction equals a central finite-difference derivative of the exact
  d^{pi(kappa)} to 1e-6 relative error.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.maze import tabular as tb
from experiments.maze import analysis as an


@pytest.fixture(scope="module")
def maze():
    """The default maze with 10% action slip, so transitions are random."""
    return tb.make_maze(slip=0.1)


def _random_policy(maze, seed):
    """A seeded stochastic policy [S, A] (Dirichlet rows)."""
    rng = np.random.default_rng(seed)
    return rng.dirichlet(np.ones(maze.n_actions), size=maze.n_states)


def _random_q(maze, seed):
    """A seeded Q table [S, A]: Q^pi of the uniform policy plus noise."""
    rng = np.random.default_rng(seed)
    return tb.q_values(maze, tb.uniform_policy(maze)) + rng.normal(
        size=(maze.n_states, maze.n_actions))


def test_maze_layout_and_optimal_return():
    """Shortest path 14; the greedy policy of Q* reaches the optimum."""
    m = tb.make_maze()
    assert tb.shortest_path_length(m) == 14
    Q = np.zeros((m.n_states, m.n_actions))
    for _ in range(200):  # value iteration
        Q = m.R + m.gamma * m.P @ Q.max(1)
    greedy = np.eye(m.n_actions)[Q.argmax(1)]
    optimum = m.exit_reward + m.step_penalty * 13
    assert tb.expected_return(m, greedy, 100) == pytest.approx(optimum)
    traj = tb.rollout(jax.random.PRNGKey(0), m.trans_ext(),
                      jnp.log(jnp.asarray(greedy) + 1e-30), m.start, 4, 100)
    assert np.all(np.asarray(traj.alive).sum(1) == 14)


def test_exact_visitation_matches_monte_carlo(maze):
    """(1 - gamma) mu0 (I - gamma P_pi)^-1 vs discounted counting."""
    pi = _random_policy(maze, 0)
    d = tb.state_action_visitation(maze, pi)
    rho = tb.state_visitation(maze, pi)
    np.testing.assert_allclose(d.sum(1), rho, atol=1e-12)
    horizon, n_ep = 150, 10000  # gamma^150 = 4.6e-4 of the mass is cut
    traj = tb.rollout(jax.random.PRNGKey(1), maze.trans_ext(),
                      jnp.log(jnp.asarray(pi)), maze.start, n_ep, horizon)
    w = jnp.asarray(tb.discount_weights(horizon, maze.gamma), jnp.float32)
    d_mc = np.asarray(tb.visitation_counts(traj, maze.n_states,
                                           maze.n_actions, w), np.float64)
    d_mc /= n_ep
    assert tb.tv_distance(d_mc, d) < 0.02
    assert tb.tv_distance(d_mc.sum(1), rho) < 0.02


def test_q_values_and_regression(maze):
    """Q^pi is the fixed point of B^pi; the exact fit copies targets on the
    support of d only; a finite budget moves Q part of the way."""
    pi = _random_policy(maze, 2)
    Q = tb.q_values(maze, pi)
    y = tb.bellman_target(maze.P, maze.R, maze.gamma, Q, pi)
    np.testing.assert_allclose(y, Q, atol=1e-10)
    Q0 = np.zeros_like(Q)
    d = np.zeros_like(Q)
    d[:5] = 0.1
    y0 = tb.bellman_target(maze.P, maze.R, maze.gamma, Q0, pi)
    fit = tb.weighted_bellman_regression(maze.P, maze.R, maze.gamma, Q0, pi, d)
    np.testing.assert_allclose(fit[:5], y0[:5])
    np.testing.assert_allclose(fit[5:], 0.0)
    part = tb.weighted_bellman_regression(maze.P, maze.R, maze.gamma, Q0, pi,
                                          d, n_updates=10.0, lr=0.5)
    np.testing.assert_allclose(part[:5], 0.5 * y0[:5])


def test_first_order_prediction_recursion_and_derivative(maze):
    """Closed form = forward recursion of (d_t, m_t); and the O(1/kappa)
    term equals d/d(1/kappa) of the exact d^{pi(kappa)} at 1/kappa = 0."""
    pi, Q = _random_policy(maze, 3), _random_q(maze, 4)
    kappa = 7.0
    A = tb.advantage(Q, pi)
    d_t, m_t = tb.timestep_masses(maze, pi, A, 700)
    w = tb.discount_weights(700, maze.gamma)
    np.testing.assert_allclose(
        tb.time_weighted_prediction(d_t, m_t, w, kappa),
        tb.first_order_prediction(maze, pi, Q, kappa), atol=1e-12)
    np.testing.assert_allclose(tb.expected_counts(maze, pi, 700),
                               d_t.sum(0), atol=1e-12)
    eps = 1e-4  # eps = 1 / kappa
    fd = (tb.state_action_visitation(maze, tb.kl_update(pi, Q, 1 / eps))
          - tb.state_action_visitation(maze, tb.kl_update(pi, Q, -1 / eps))
          ) / (2 * eps)
    first = (1 - maze.gamma) * tb.discounted_advantage_mass(maze, pi, A)
    assert np.abs(fd - first).max() <= 1e-6 * np.abs(first).max()
    pred = tb.first_order_prediction(maze, pi, Q, 1 / eps)
    np.testing.assert_allclose(
        (pred - tb.state_action_visitation(maze, pi)) / eps, first,
        rtol=1e-9, atol=1e-15)


def test_prediction_error_shrinks_quadratically(maze):
    """TV(pred, post) ~ kappa^-2 and below TV(on-policy, post) ~ kappa^-1."""
    pi, Q = _random_policy(maze, 5), _random_q(maze, 6)
    kappas = np.logspace(0.5, 2.5, 9)
    tv_pred, tv_on = an.kappa_sweep(maze, pi, Q, kappas)
    assert np.all(tv_pred < tv_on)
    assert an.loglog_slope(kappas, tv_pred) <= -1.8
    assert abs(an.loglog_slope(kappas, tv_on) + 1.0) < 0.2


def test_foda_weights_and_delta():
    """delta is the running sum of A along the episode; weights clip at 0."""
    m = tb.make_maze()
    pi = tb.uniform_policy(m)
    A = tb.advantage(_random_q(m, 7), pi)
    traj = tb.rollout(jax.random.PRNGKey(2), m.trans_ext(), jnp.log(pi),
                      m.start, 4, 100)  # the shapes of the test above
    delta = np.asarray(tb.trajectory_delta(traj, jnp.asarray(A, jnp.float32)))
    s, a = np.asarray(traj.states), np.asarray(traj.actions)
    np.testing.assert_allclose(delta, np.cumsum(A[s, a], axis=1), rtol=1e-5,
                               atol=1e-5)
    w = np.asarray(tb.foda_weights(jnp.array([-3.0, 0.0, 1.0]), 2.0))
    np.testing.assert_allclose(w, [0.0, 1.0, 1.5])


def test_quick_run_writes_tables_and_plots(tmp_path):
    """The --quick experiment writes its files; FoDA is closer to d_post than
    on-policy at iterations 20 and 80.  Exact: strictly, both iterations.
    Sampled: strictly at 20; at 80 the remaining shift is below the sampling
    noise floor, so there only 'not worse beyond the noise floor'."""
    from experiments.maze.main import main

    summary = main(["--quick", "--out", str(tmp_path)])
    for name in ("maze.png", "learning_curves.png", "fig4_sampled.png",
                 "fig4_exact.png", "kappa_sweep.png", "tv_curves.png",
                 "results.md", "results.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    text = (tmp_path / "results.md").read_text()
    assert "| 20 | exact |" in text and "| 80 | sampled |" in text
    assert json.loads((tmp_path / "results.json").read_text())["quick"]
    tv = summary["tv"]
    for k in ("20", "80"):
        assert tv["exact"][k]["foda"]["mean"] < tv["exact"][k]["on_policy"][
            "mean"]
    assert tv["sampled"]["20"]["foda"]["mean"] < tv["sampled"]["20"][
        "on_policy"]["mean"]
    s80 = tv["sampled"]["80"]
    assert s80["foda"]["mean"] <= (s80["on_policy"]["mean"]
                                   + s80["noise_floor"]["mean"])
    for sweep in summary["sweeps"].values():
        assert sweep["slope_pred"] <= -1.8
    # The prefix log-ratio and the policy-fitted scale stay at or below
    # on-policy on the whole (exact) curve and below the buffer; the
    # deployed Delta~ with the paper's in-batch scale does not, even with
    # the true V of pi_k.
    curves = summary["curves"]["exact"]
    for name in ("logratio_unit", "exact_fit"):
        assert curves[name]["above_on"] == [], name
        assert curves[name]["not_below_buffer"] == [], name
    for name in ("tilde_true_paper", "tilde_learned_paper"):
        assert 20 in curves[name]["above_on"], name


def test_weight_functions_reference_values():
    """Hand-computed values of the pure weight functions (weights.py)."""
    from experiments.maze import weights as wt

    assert wt.masked_mean(np.array([1.0, -2.0, 3.0]),
                          np.array([1.0, 1.0, 0.0])) == pytest.approx(-0.5)
    h = np.array([1.0, -0.5, 2.0])
    assert wt.policy_fit_eta(0.5 * h, h, np.ones(3)) == pytest.approx(0.5)
    eta, b = wt.policy_fit_affine(0.5 * h + 0.1, h, np.ones(3))
    assert (eta, b) == (pytest.approx(0.5), pytest.approx(0.1))
    # Episode r = (-0.1, -0.1, 1.0), V(s_0..s_2) = (-1, -0.5, 0.2), the last
    # step terminal, gamma = 0.9: D = 0.45, 1.03, 1.83 by hand.
    D = wt.td_prefix_delta(ret=np.array([-0.1, -0.2, 0.8]),
                           terminated=np.array([False, False, True]),
                           v_next=np.array([-0.5, 0.2, 5.0]),
                           v_s0=np.full(3, -1.0),
                           v_sum=np.array([0.0, -0.5, -0.3]), gamma=0.9)
    np.testing.assert_allclose(D, [0.45, 1.03, 1.83])
    np.testing.assert_allclose(wt.episode_prefix_sum(
        np.array([1.0, 2.0, 3.0, 4.0, 5.0]),
        np.array([True, False, True, False, False])), [1, 3, 3, 7, 12])
    np.testing.assert_allclose(wt.log_ratio_factor(
        np.array([0.1, -0.3, 0.2, 0.5, -2.0]),
        np.array([True, False, True, False, True])),
        [1.1, 0.8, 1.2, 1.7, 0.0])
    np.testing.assert_allclose(wt.clipped_factor(np.array([-20.0, 0, 1]),
                                                 0.1), [0.0, 1.0, 1.1])
    np.testing.assert_allclose(wt.code_factor(np.array([-1.0, 2.0]), 0.5),
                               [1.0, 2.0])
    np.testing.assert_allclose(wt.affine_factor(
        np.ones(2), np.array([0.0, 1.0]), 0.5, 0.1), [1.6, 1.7])
    jd = wt.clipped_factor(jnp.array([-20.0, 0.0]), 0.1)  # jax arrays too
    np.testing.assert_allclose(np.asarray(jd), [0.0, 1.0])


def test_delta_estimators_exact_and_sampled(maze):
    """Delta~ telescopes; D = Delta~ - (1 - gamma) sum_{j=1}^{t+1} V(s_j);
    the exact masses of a telescoped Delta match Monte Carlo (slip 0.1)."""
    from experiments.maze import estimators as es
    from experiments.maze import weights as wt

    pi, V = _random_policy(maze, 8), np.random.default_rng(9).normal(
        size=maze.n_states)
    traj = tb.rollout(jax.random.PRNGKey(3), maze.trans_ext(),
                      jnp.log(jnp.asarray(pi)), maze.start, 20000, 20)
    tilde = np.asarray(es.trajectory_sums(
        traj, es.value_increment(maze, V, 1.0)), np.float64)
    np.testing.assert_allclose(
        tilde, np.asarray(tb.practical_delta(traj, maze.R, V)), atol=1e-4)
    D = np.asarray(es.trajectory_sums(
        traj, es.value_increment(maze, V, maze.gamma)), np.float64)
    s, s2 = np.asarray(traj.states), np.asarray(traj.next_states)
    alive = np.asarray(traj.alive)
    term = s2 == maze.n_states
    v_next = np.where(term, 0.0, V[np.minimum(s2, maze.n_states - 1)])
    v_sum = np.cumsum(np.where(alive, v_next, 0.0), axis=1) - v_next * alive
    ret = tilde - v_next + V[s[:, :1]]  # C_t
    np.testing.assert_allclose(wt.td_prefix_delta(
        ret, term, v_next, V[s[:, :1]], v_sum, maze.gamma)[alive], D[alive],
        atol=1e-4)
    np.testing.assert_allclose(
        (tilde - D)[alive],
        ((1 - maze.gamma) * (v_sum + (1 - term) * v_next))[alive], atol=1e-4)
    _, m_t = es.increment_masses(maze, pi, es.value_increment(maze, V, 1.0),
                                 20)
    a = np.asarray(traj.actions)
    mc = np.zeros_like(m_t[0])
    np.add.at(mc, (s[alive], a[alive]), tilde[alive])
    exact = m_t.sum(0)
    assert np.abs(mc / 20000 - exact).max() < 0.03 * np.abs(exact).max()


def test_td_value_fit_reaches_v_pi(maze):
    """TD(0) with an exact fit on pi-proportional counts converges to V^pi;
    a finite budget moves V part of the way."""
    pi = _random_policy(maze, 10)
    counts = tb.state_visitation(maze, pi)[:, None] * pi
    V = np.zeros(maze.n_states)
    for _ in range(600):
        V = tb.td_value_fit(maze.P, maze.R, maze.gamma, V, counts)
    np.testing.assert_allclose(
        V, tb.state_values(tb.q_values(maze, pi), pi), atol=1e-8)
    part = tb.td_value_fit(maze.P, maze.R, maze.gamma, np.zeros_like(V),
                           np.ones_like(pi), n_updates=maze.n_states * 1.0)
    np.testing.assert_allclose(part, 0.5 * maze.R.mean(1))
