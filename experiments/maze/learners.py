"""Tabular learners of Figure 2: Q fitted under four training distributions.

One iteration k of every learner (all in JAX, ``lax.scan`` over iterations,
``vmap`` over seeds):

1. roll out ``n_episodes`` episodes of pi_k and add their (s, a) step counts to
   the replay buffer (a count table: a tabular learner needs nothing else);
2. pick the training distribution d (normalised step counts):
   * ``buffer``: every step in the buffer (uniform replay), pi_0 .. pi_k;
   * ``on_policy``: the fresh episodes of pi_k;
   * ``post_update``: fresh episodes of the tentative pi_{k+1} = pi_k
     exp(Q_k / kappa), which costs extra environment steps (toy only);
   * ``foda``: the fresh pi_k episodes, step t reweighted by
     max(0, 1 + delta_t / kappa), delta_t = sum_{i<=t} A_k(s_i, a_i);
3. Q_{k+1} = weighted Bellman regression of B^{pi_k} Q_k under d
   (``tabular.weighted_bellman_regression``);
4. pi_{k+1} = pi_k exp(Q_{k+1} / kappa) (Eq. 8).

The maze is deterministic, so a sampled transition's target
r + gamma (1 - term) V_Q(s') equals the model-based B^{pi_k} Q(s, a); the fit
uses the latter, restricted by d to the sampled pairs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from foda_jax import tabular as tb

LEARNERS = ("buffer", "on_policy", "post_update", "foda")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Hyper-parameters shared by all learners (see docs/maze.md).

    kappa: KL coefficient of Eq. 8.  n_episodes: episodes of pi_k per
    iteration.  horizon: episode time limit.  n_sweeps, n_updates, lr: the
    regression budget (``weighted_bellman_regression``).
    """

    n_iterations: int = 100
    n_episodes: int = 4
    horizon: int = 100
    kappa: float = 0.5
    n_sweeps: int = 3
    n_updates: float = 100.0
    lr: float = 0.5


def _training_counts(learner, key, tables, cfg, log_pi, Q, traj, buffer):
    """[S, A] step counts (possibly weighted) that define d for ``learner``."""
    trans, start, n_s, n_a = tables["trans"], tables["start"], *Q.shape
    if learner == "buffer":
        return buffer
    if learner == "on_policy":
        return tb.visitation_counts(traj, n_s, n_a)
    if learner == "post_update":
        log_tent = tb.kl_update_log(log_pi, Q, cfg.kappa)
        post = tb.rollout(key, trans, log_tent, start, cfg.n_episodes,
                          cfg.horizon)
        return tb.visitation_counts(post, n_s, n_a)
    if learner == "foda":
        A = tb.advantage(Q, jnp.exp(log_pi))
        w = tb.foda_weights(tb.trajectory_delta(traj, A), cfg.kappa)
        return tb.visitation_counts(traj, n_s, n_a, w)
    raise ValueError(f"unknown learner {learner!r}; choose from {LEARNERS}")


def make_train(maze: tb.Maze, cfg: LearnerConfig, learner: str):
    """Returns a jitted ``train(keys [n_seeds]) -> history``.

    history (leading axes [n_seeds, n_iterations]): ``log_pi`` [.., S, A]
    (pi_k, before iteration k's update), ``Q`` [.., S, A] (Q_k), ``buffer``
    [.., S, A] (buffer step counts after adding iteration k's episodes),
    ``steps`` [..] (environment steps of pi_k's episodes) and ``d`` [.., S, A]
    (the normalised training distribution used at iteration k).
    """
    if learner not in LEARNERS:
        raise ValueError(f"unknown learner {learner!r}; choose from {LEARNERS}")
    tables = dict(trans=jnp.asarray(maze.trans_ext(), jnp.float32),
                  start=maze.start)
    P = jnp.asarray(maze.P, jnp.float32)
    R = jnp.asarray(maze.R, jnp.float32)
    n_s, n_a = maze.n_states, maze.n_actions

    def iteration(carry, key):
        log_pi, Q, buffer = carry
        k_on, k_post = jax.random.split(key)
        traj = tb.rollout(k_on, tables["trans"], log_pi, maze.start,
                          cfg.n_episodes, cfg.horizon)
        c_on = tb.visitation_counts(traj, n_s, n_a)
        buffer = buffer + c_on
        counts = _training_counts(learner, k_post, tables, cfg, log_pi, Q,
                                  traj, buffer)
        d = tb.normalise(counts)
        pi = jnp.exp(log_pi)
        Q_new = tb.weighted_bellman_regression(
            P, R, maze.gamma, Q, pi, d, cfg.n_sweeps, cfg.n_updates, cfg.lr)
        log_pi_new = tb.kl_update_log(log_pi, Q_new, cfg.kappa)
        out = dict(log_pi=log_pi, Q=Q, buffer=buffer, steps=c_on.sum(), d=d)
        return (log_pi_new, Q_new, buffer), out

    def train_one(key):
        log_pi = jnp.full((n_s, n_a), -jnp.log(n_a), jnp.float32)
        init = (log_pi, jnp.zeros((n_s, n_a)), jnp.zeros((n_s, n_a)))
        keys = jax.random.split(key, cfg.n_iterations)
        _, hist = jax.lax.scan(iteration, init, keys)
        return hist

    return jax.jit(jax.vmap(train_one))
