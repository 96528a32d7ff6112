"""The prefix log-ratio of foda-lr: L per replay slot, refreshed over the whole buffer.

foda-lr weights the critic loss with ``w = omega * f``,
``f = max(0, 1 + L_t)``, where

    L_t = sum_{j<=t} [log pi_new(a_j|s_j) - log pi_old(a_j|s_j)]

runs over the sample's own episode up to its step t (docs/methods.md,
"foda-lr"). ``pi_old`` and ``pi_new`` are the actor's parameters at the
previous refresh and now. A refresh (:func:`refresh`) computes both
log-probabilities of every stored (s, a), their difference x per slot, and
the prefix sums of x along each env's stored stream:

* env e's transition of insertion round n is at slot ``(n E + e) % capacity``
  (:mod:`foda_jax.replay`), so the [capacity / E, E] reshape of the slots
  holds each env's stream in a column, rounds in rows; the rows are rotated
  so that the oldest stored round comes first;
* a sum restarts at every episode start (stored t == 0) and at the oldest
  stored round: there the episode's earlier steps were overwritten in the
  ring, so its prefix is TRUNCATED to the steps still stored;
* unwritten slots get L = 0.

The segmented sum is an associative scan (:func:`segmented_cumsum`), not a
cumulative sum minus the sum at the segment start, which loses float32
precision over long buffers.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from foda_jax import networks

Array = jax.Array


def segmented_cumsum(x: Array, start: Array) -> Array:
    """Prefix sums of ``x`` along axis 0 that restart wherever ``start`` is True.

    x: [T, ...] float, start: [T, ...] bool (same shape). Returns y with
    y[i] = x[i] + (y[i-1] if not start[i] else 0), y[0] = x[0], per column.
    One ``jax.lax.associative_scan`` (O(log T) depth), each element a
    (segment started, running sum) pair.
    """
    def combine(a, b):
        start_a, sum_a = a
        start_b, sum_b = b
        return start_a | start_b, jnp.where(start_b, sum_b, sum_a + sum_b)
    return jax.lax.associative_scan(combine, (start, x))[1]


def stream_rows(pos: Array, count: Array, capacity: int, num_envs: int):
    """The [capacity / E, E] view's rows in insertion order, and the rounds held.

    pos, count: the ReplayState's next slot and insertions so far (int32 []).
    Returns (order int32 [R], held int32 []): ``order[i]`` is the row of the
    i-th oldest stored round (R = capacity / E rows; once the ring has
    wrapped, the oldest round is the row of ``pos``), ``held`` the number
    of stored rounds, so ``order[:held]`` are the written rows.
    """
    rows = capacity // num_envs
    oldest = jnp.where(count >= capacity, pos // num_envs, 0)
    order = (oldest + jnp.arange(rows, dtype=jnp.int32)) % rows
    return order, jnp.minimum(count, capacity) // num_envs


def buffer_prefix_sums(x: Array, t: Array, pos: Array, count: Array, num_envs: int) -> Array:
    """L [capacity]: per-slot ``x`` [capacity] summed along each env's stored episode prefix.

    t [capacity] is each slot's stored episode step; pos/count as in
    :func:`stream_rows`. A sum restarts at t == 0 and at the oldest stored
    round (truncation); unwritten slots get 0. float32.
    """
    cap = x.shape[0]
    order, held = stream_rows(pos, count, cap, num_envs)
    grid = lambda a: a.reshape(cap // num_envs, num_envs)[order]  # noqa: E731  oldest round first
    first = (jnp.arange(cap // num_envs) == 0)[:, None]
    sums = segmented_cumsum(grid(x.astype(jnp.float32)), (grid(t) == 0) | first)
    sums = jnp.where((jnp.arange(cap // num_envs) < held)[:, None], sums, 0.0)
    return jnp.zeros((cap // num_envs, num_envs), jnp.float32).at[order].set(sums).reshape(cap)


def slot_log_ratio(actor: networks.Actor, new_params, old_params, obs: Array, action: Array,
                   block: int) -> Array:
    """x [B] = log pi_new(a|s) - log pi_old(a|s) of stored rows obs [B, obs], action [B, act].

    Both policies run as ONE forward over the two parameter sets (vmapped),
    so identical parameters give x = 0 exactly. The rows go through
    ``jax.lax.map`` in blocks of ``block``, so activations stay
    [2, block, hidden] whatever B.
    """
    params = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), new_params, old_params)

    def row(inputs):
        o, a = inputs
        mean, log_std = jax.vmap(actor.apply, in_axes=(0, None))(params, o)  # [2, act]
        logp = networks.action_log_prob(mean, log_std, a[None, :])
        return logp[0] - logp[1]
    return jax.lax.map(row, (obs, action), batch_size=min(block, obs.shape[0]))


def refresh(actor: networks.Actor, new_params, old_params, buffer, num_envs: int, block: int):
    """The buffer with every slot's ``log_ratio`` recomputed (:func:`buffer_prefix_sums` of
    :func:`slot_log_ratio`) between ``old_params`` and ``new_params``."""
    data = buffer.data
    x = slot_log_ratio(actor, new_params, old_params, data.obs, data.action, block)
    return buffer.replace(log_ratio=buffer_prefix_sums(x, data.t, buffer.pos, buffer.count, num_envs))
