"""Ring-buffer replay as pure functions over a frozen ``ReplayState``.

The buffer holds fixed-size arrays inside the training state. One insertion
call writes ``num_envs`` transitions (one per env) at consecutive slots, so
env ``e``'s transition of insertion round ``n`` sits at slot
``(n * num_envs + e) % capacity`` (capacity is a multiple of num_envs).

* ``sample`` draws uniformly from every written slot (the LFIW slow buffer);
* ``sample_recent`` draws from the most recent ``k`` insertions (the LFIW
  fast buffer: a window of the same arrays, no second copy);
* ``close_episodes`` fills in each finished episode's length, from which
  ReMERT's steps-to-end h is computed; ``steps_to_end`` reads it;
* ``log_ratio`` (only when foda-lr is compiled in) holds each slot's prefix
  log-ratio L, written by :func:`foda_jax.experimental.logratio.refresh`; ``add`` sets
  it to 0 on the slots it writes (f = 1 until the next refresh).

Samplers return indices; ``gather`` turns indices into a batch. No sampler
ever returns an unwritten slot.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from foda_jax.envs.wrapper import Transition

Array = jax.Array


@struct.dataclass
class ReplayState:
    """Ring buffer. ``data`` fields have leading axis ``capacity``.

    ``ep_len`` is each slot's episode length once that episode ended, -1
    while it runs. ``count`` is the number of insertions ever made (so
    ``min(count, capacity)`` slots are valid), ``pos`` the next slot.
    """

    data: Transition
    env_id: Array  # int32 [capacity]
    ep_len: Array  # int32 [capacity]
    priority: Array  # float32 [capacity] (PER; 0 on unwritten slots)
    pos: Array  # int32 []
    count: Array  # int32 []
    log_ratio: Optional[Array] = None  # float32 [capacity] (foda-lr's L; None when not compiled in)


def init(example: Transition, capacity: int, log_ratio: bool = False) -> ReplayState:
    """Empty buffer shaped like one unbatched ``example`` transition (with a zero
    ``log_ratio`` [capacity] if ``log_ratio``)."""
    data = jax.tree_util.tree_map(
        lambda x: jnp.zeros((capacity,) + jnp.shape(x), jnp.asarray(x).dtype), example
    )
    return ReplayState(
        data=data,
        env_id=jnp.zeros((capacity,), jnp.int32),
        ep_len=jnp.full((capacity,), -1, jnp.int32),
        priority=jnp.zeros((capacity,), jnp.float32),
        pos=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),
        log_ratio=jnp.zeros((capacity,), jnp.float32) if log_ratio else None,
    )


def capacity(state: ReplayState) -> int:
    """Number of slots (static)."""
    return state.env_id.shape[0]


def size(state: ReplayState) -> Array:
    """Number of valid slots, min(count, capacity)."""
    return jnp.minimum(state.count, capacity(state))


def add(state: ReplayState, batch: Transition, prioritized: bool = False) -> ReplayState:
    """Insert a batch of ``num_envs`` transitions (leading env axis); O(num_envs).

    With ``prioritized`` (static) new slots get the buffer's current maximum
    priority (PER's rule, an O(capacity) max), else priority 1.
    """
    cap = capacity(state)
    n = batch.reward.shape[0]
    idx = (state.pos + jnp.arange(n, dtype=jnp.int32)) % cap
    env_id = jnp.arange(n, dtype=jnp.int32)
    if n == 1:  # see _scatter_rows
        idx, batch, env_id = _scatter_rows(idx, batch, env_id, cap)
    put = lambda buf, x: buf.at[idx].set(x, mode="drop")  # noqa: E731
    pmax = jnp.maximum(jnp.max(state.priority), 1.0) if prioritized else jnp.float32(1.0)
    if state.log_ratio is not None:
        state = state.replace(log_ratio=put(state.log_ratio, jnp.zeros(idx.shape, jnp.float32)))
    return state.replace(
        data=jax.tree_util.tree_map(put, state.data, batch),
        env_id=put(state.env_id, env_id),
        ep_len=put(state.ep_len, jnp.full(idx.shape, -1, jnp.int32)),
        priority=put(state.priority, jnp.full(idx.shape, pmax, jnp.float32)),
        pos=(state.pos + n) % cap,
        count=state.count + n,
    )


def _scatter_rows(idx: Array, batch: Transition, env_id: Array, cap: int):
    """One env's insert as a two-row scatter whose second row (slot ``cap``) is dropped.

    A one-row scatter becomes a dynamic-update-slice, which XLA's CPU backend
    fuses into the learn step's buffer gathers when no branch separates them,
    and then copies the whole buffer every iteration (docs/performance.md);
    a scatter it keeps in place.
    """
    pad = lambda x: jnp.concatenate([x, x])  # noqa: E731
    return (jnp.concatenate([idx, jnp.full((1,), cap, jnp.int32)]),
            jax.tree_util.tree_map(pad, batch), pad(env_id))


def close_episodes(state: ReplayState, batch: Transition, max_len: int) -> ReplayState:
    """Record episode lengths for episodes that ended in the batch just added.

    Must be called right after ``add(state, batch)``. For env e whose
    transition ended its episode (terminated or truncated) with length
    L = t + 1, the slots of that episode's last min(L, max_len, rounds held)
    transitions get ep_len = L. Cost O(num_envs * max_len) (masked scatter).
    """
    cap = capacity(state)
    n = batch.reward.shape[0]
    done = batch.terminated | batch.truncated
    length = batch.t + 1  # [n]
    j = jnp.arange(max_len, dtype=jnp.int32)  # steps back from the last transition
    last = (state.pos - n + jnp.arange(n, dtype=jnp.int32)) % cap  # slots just written
    slots = (last[:, None] - j[None, :] * n) % cap  # [n, max_len]
    held = size(state) // n  # insertion rounds still in the buffer
    ok = done[:, None] & (j[None, :] < length[:, None]) & (j[None, :] < held)
    slots = jnp.where(ok, slots, cap)  # cap is out of range -> dropped
    vals = jnp.broadcast_to(length[:, None], slots.shape)
    ep_len = state.ep_len.at[slots.reshape(-1)].set(vals.reshape(-1), mode="drop")
    return state.replace(ep_len=ep_len)


def steps_to_end(state: ReplayState, idx: Array, running_t: Array) -> Array:
    """ReMERT's h for slots ``idx``: steps from the transition to its episode's end.

    h = L - 1 - t for a finished episode of length L (0 at its last step);
    for a running episode, the end is taken to be the newest transition of
    that env, h = (running_t[env] - 1) - t, with running_t [num_envs] the
    envs' current ``EnvState.t``.
    """
    t = state.data.t[idx]
    length = state.ep_len[idx]
    cur = running_t[state.env_id[idx]]
    return jnp.where(length >= 0, length - 1 - t, cur - 1 - t).astype(jnp.float32)


def sample(state: ReplayState, key: Array, n: int) -> Array:
    """``n`` slot indices uniform over the valid slots (int32 [n])."""
    return jax.random.randint(key, (n,), 0, jnp.maximum(size(state), 1), dtype=jnp.int32)


def sample_recent(state: ReplayState, key: Array, n: int, k: int) -> Array:
    """``n`` indices uniform over the most recent min(k, size) insertions."""
    window = jnp.maximum(jnp.minimum(size(state), k), 1)
    back = jax.random.randint(key, (n,), 0, window, dtype=jnp.int32)
    return (state.pos - 1 - back) % capacity(state)


def sample_prioritized(state: ReplayState, key: Array, n: int, alpha: Array) -> Array:
    """``n`` indices with P(i) proportional to priority_i^alpha (valid slots only).

    Uses inverse-CDF sampling over the whole buffer (a cumulative sum and a
    sorted search), with no host-side tree.
    """
    p = jnp.where(state.priority > 0, state.priority, 0.0) ** alpha
    p = jnp.where(jnp.arange(capacity(state)) < size(state), p, 0.0)
    cdf = jnp.cumsum(p)
    u = jax.random.uniform(key, (n,), jnp.float32) * cdf[-1]
    idx = jnp.searchsorted(cdf, u, side="right").astype(jnp.int32)
    return jnp.minimum(idx, size(state) - 1)


def per_probabilities(state: ReplayState, idx: Array, alpha: Array) -> Array:
    """P(i) of the prioritized sampler for slots ``idx`` (float32 [n])."""
    p = jnp.where(jnp.arange(capacity(state)) < size(state), state.priority, 0.0) ** alpha
    return p[idx] / jnp.sum(p)


def set_priority(state: ReplayState, idx: Array, value: Array) -> ReplayState:
    """Overwrite PER priorities of slots ``idx`` with ``value`` (> 0)."""
    return state.replace(priority=state.priority.at[idx].set(value))


def gather(state: ReplayState, idx: Array) -> Transition:
    """The batch of transitions at slots ``idx`` (leading axis len(idx))."""
    return jax.tree_util.tree_map(lambda buf: buf[idx], state.data)


def nbytes(example: Transition, capacity_: int, log_ratio: bool = False) -> int:
    """Bytes the buffer will take for ``capacity_`` slots of ``example`` (and a ``log_ratio``)."""
    leaves = jax.tree_util.tree_leaves(example)
    per = sum(jnp.asarray(x).size * jnp.asarray(x).dtype.itemsize for x in leaves)
    return int(capacity_ * (per + 4 + 4 + 4 + (4 if log_ratio else 0)))

