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

Alongside, every learner fits a state-value table V by TD(0) on its replay
buffer with the same budget (``tabular.td_value_fit``), as the deep-RL FoDA
code trains its value net on replay batches; the maze study evaluates the
practical Delta~ and the TD-prefix Delta with this learned V.

The maze is deterministic, so a sampled transition's target
r + gamma (1 - term) V_Q(s') equals the model-based B^{pi_k} Q(s, a); the fit
uses the latter, restricted by d to the sampled pairs.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from experiments.maze import tabular as tb

LEARNERS = ("buffer", "on_policy", "post_update", "foda")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """Hyper-parameters shared by all learners (see docs/maze.md).

    n_iterations, n_episodes (episodes of pi_k per iteration), horizon (the
    episode time limit) and n_sweeps (Bellman backups per iteration) fix the
    shapes of the computation; kappa (KL coefficient of Eq. 8), n_updates and
    lr (the regression budget, ``weighted_bellman_regression``; n_updates may
    be inf for the exact solve) are passed to ``train`` as traced scalars, so
    a sweep over them does not recompile.
    """

    n_iterations: int = 100
    n_episodes: int = 4
    horizon: int = 100
    n_sweeps: int = 1
    kappa: float = 2.0
    n_updates: float = 100.0
    lr: float = 0.5

    def hyper(self) -> dict:
        """The traced hyper-parameters as a dict of float32 scalars."""
        return {k: jnp.float32(getattr(self, k))
                for k in ("kappa", "n_updates", "lr")}


def _training_counts(key, maze, cfg, hyper, log_pi, Q, traj, buffer):
    """The [S, A] step counts (possibly weighted) defining d, one per learner,
    as a tuple of branch functions ordered like ``LEARNERS``."""
    n_s, n_a = Q.shape

    def buffer_counts():
        return buffer

    def on_policy_counts():
        return tb.visitation_counts(traj, n_s, n_a)

    def post_update_counts():
        log_tent = tb.kl_update_log(log_pi, Q, hyper["kappa"])
        post = tb.rollout(key, maze.trans_ext(), log_tent, maze.start,
                          cfg.n_episodes, cfg.horizon)
        return tb.visitation_counts(post, n_s, n_a)

    def foda_counts():
        A = tb.advantage(Q, jnp.exp(log_pi))
        w = tb.foda_weights(tb.trajectory_delta(traj, A), hyper["kappa"])
        return tb.visitation_counts(traj, n_s, n_a, w)

    return (buffer_counts, on_policy_counts, post_update_counts, foda_counts)


def make_train(maze: tb.Maze, cfg: LearnerConfig):
    """Returns a jitted ``train(keys [n_seeds], learner, hyper) -> history``.

    ``learner`` is an index into ``LEARNERS`` (traced: the four learners share
    one compilation; use ``learner_index``); ``hyper`` is ``cfg.hyper()`` or
    any dict with the same keys.  history (leading axes [n_seeds,
    n_iterations]): ``log_pi`` [.., S, A] (pi_k, before iteration k's update),
    ``Q`` [.., S, A] (Q_k), ``buffer`` [.., S, A] (buffer step counts after
    adding iteration k's episodes), ``steps`` [..] (environment steps of
    pi_k's episodes) and ``d`` [.., S, A] (the normalised training
    distribution of iteration k) and ``V`` [.., S] (the value table learned
    by TD(0) on the buffer, after iteration k's episodes were added).
    """
    P = jnp.asarray(maze.P, jnp.float32)
    R = jnp.asarray(maze.R, jnp.float32)
    n_s, n_a = maze.n_states, maze.n_actions

    def iteration(learner, hyper, carry, key):
        log_pi, Q, buffer, V = carry
        k_on, k_post = jax.random.split(key)
        traj = tb.rollout(k_on, maze.trans_ext(), log_pi, maze.start,
                          cfg.n_episodes, cfg.horizon)
        c_on = tb.visitation_counts(traj, n_s, n_a)
        buffer = buffer + c_on
        V = tb.td_value_fit(P, R, maze.gamma, V, buffer, hyper["n_updates"],
                            hyper["lr"])
        branches = _training_counts(k_post, maze, cfg, hyper, log_pi, Q, traj,
                                    buffer)
        d = tb.normalise(jax.lax.switch(learner, branches))
        Q_new = tb.weighted_bellman_regression(
            P, R, maze.gamma, Q, jnp.exp(log_pi), d, cfg.n_sweeps,
            hyper["n_updates"], hyper["lr"])
        log_pi_new = tb.kl_update_log(log_pi, Q_new, hyper["kappa"])
        out = dict(log_pi=log_pi, Q=Q, buffer=buffer, steps=c_on.sum(), d=d,
                   V=V)
        return (log_pi_new, Q_new, buffer, V), out

    def train_one(key, learner, hyper):
        log_pi = jnp.full((n_s, n_a), -jnp.log(n_a), jnp.float32)
        init = (log_pi, jnp.zeros((n_s, n_a)), jnp.zeros((n_s, n_a)),
                jnp.zeros((n_s,)))
        keys = jax.random.split(key, cfg.n_iterations)
        _, hist = jax.lax.scan(lambda c, k: iteration(learner, hyper, c, k),
                               init, keys)
        return hist

    return jax.jit(jax.vmap(train_one, in_axes=(0, None, None)))


def learner_index(name: str) -> int:
    """Position of a learner name in ``LEARNERS`` (raises on unknown names)."""
    if name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; choose from {LEARNERS}")
    return LEARNERS.index(name)
