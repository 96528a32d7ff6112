"""The runs of one program split by learner set: each group trains only the learners its methods use.

A comparison program (``foda-compare``) compiles the union of its
methods' auxiliary learners, so in one vmap over all runs every run trains
every learner: a SAC run also trains LFIW's discriminator and FoDA's value
net, and multiplies their factors away (``weighting.select``). With
``Config.group_runs`` the learning chunk instead splits the runs into
consecutive groups of methods that use the same auxiliary networks
(:func:`run_groups`: sac | lfiw, remert | foda in the paper's comparison)
and steps each group's vmap with its own learners, all inside one
``lax.scan`` body, so XLA may run the groups' independent work side by side.

The run-stacked state keeps the union's layout: a group's state is its
runs' slice with the learners it does not train set to None
(:func:`to_group`), restored unchanged after the chunk (:func:`from_group`).
Each run's weights, losses and updates are those of the union program (a
switched-off factor is exactly 1 there); a learner a run does not use stays
at its initial parameters, and its metrics are NaN for that run. Likewise
the buffer records episode lengths (ReMERT's h) only for the runs whose
group has ReMERT.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from foda_jax import train
from foda_jax.agent import Agent, build
from foda_jax.config import LEARNERS

Groups = Tuple[Tuple[frozenset, int], ...]  # ((learners, runs), ...) in run order
FREE = frozenset({"remert"})  # learners without a network (ReMERT's episode bookkeeping): no group of their own
OPTIONAL = {"disc": "disc", "value": "value", "errnet": "errnet", "actor_old": "logratio"}  # field -> learner


def run_groups(methods: Sequence[str]) -> Optional[Groups]:
    """The groups of runs whose methods are ``methods`` (one entry per run, in run order):
    consecutive runs whose methods' learners differ only by :data:`FREE` share a group, whose
    learners are the union of its methods'. None when all runs form one group (nothing to split)."""
    out: List[Tuple[frozenset, frozenset, int]] = []  # (key, learners, runs)
    for m in methods:
        key = LEARNERS[m] - FREE
        if out and out[-1][0] == key:
            out[-1] = (key, out[-1][1] | LEARNERS[m], out[-1][2] + 1)
        else:
            out.append((key, LEARNERS[m], 1))
    return tuple((ls, n) for _, ls, n in out) if len(out) > 1 else None


def groups_of(layout, labels: Sequence[Dict[str, object]]) -> Optional[Groups]:
    """The run groups of a program of runs labelled ``labels`` (each with a "method") under the
    resolved ``layout`` (a :class:`foda_jax.layout.Layout`): :func:`run_groups` of their methods
    if ``layout.group_runs``, else None."""
    return run_groups([lab["method"] for lab in labels]) if layout.group_runs else None


def group_agents(agent: Agent, groups: Groups) -> Tuple[Agent, ...]:
    """One Agent per group: ``agent``'s Config with the group's learners, on the same env spec and layout."""
    return tuple(build(dataclasses.replace(agent.cfg, learners=ls), agent.spec, agent.layout) for ls, _ in groups)


def to_group(state: train.TrainState, learners: frozenset) -> train.TrainState:
    """``state`` (any leading axes) with the learners not in ``learners`` set to None."""
    drop = {f: None for f, learner in OPTIONAL.items() if learner not in learners}
    if "logratio" not in learners and state.replay.log_ratio is not None:
        drop["replay"] = state.replay.replace(log_ratio=None)
    return state.replace(**drop)


def from_group(part: train.TrainState, full: train.TrainState) -> train.TrainState:
    """``part`` with the learners :func:`to_group` dropped taken back from ``full`` (the same runs)."""
    back = {f: getattr(full, f) for f in OPTIONAL if getattr(part, f) is None and getattr(full, f) is not None}
    if part.replay.log_ratio is None and full.replay.log_ratio is not None:
        back["replay"] = part.replay.replace(log_ratio=full.replay.log_ratio)
    return part.replace(**back)


def _runs(tree, lo: int, hi: int):
    return jax.tree_util.tree_map(lambda x: x[lo:hi], tree)


def _merge_metrics(parts: Sequence[Dict[str, jax.Array]]) -> Dict[str, jax.Array]:
    """Per-group metrics {name: [R_g, n]} -> {name: [R, n]}, NaN where a group has no such metric."""
    names = sorted({k for p in parts for k in p})
    out = {}
    for k in names:
        like = next(p[k] for p in parts if k in p)
        out[k] = jnp.concatenate([p[k] if k in p else jnp.full(p[next(iter(p))].shape, jnp.nan, like.dtype)
                                  for p in parts])
    return out


def grouped_chunk(agents: Sequence[Agent], groups: Groups, length: int, phase: str = "any") -> Callable:
    """``chunk(state [R]) -> (state [R], metrics [R, length])``: :func:`train.make_chunk`'s
    ``length`` iterations with every group (:data:`Groups`, run counts summing to R) stepped by
    its own Agent (:func:`group_agents`), each group vmapped over its runs, in one scan."""
    bounds, lo = [], 0
    for _, n in groups:
        bounds.append((lo, lo + n))
        lo += n
    steps = [jax.vmap(lambda s, a=a: train.update(a, s, train.RUN_AXIS, phase), axis_name=train.RUN_AXIS)
             for a in agents]

    def chunk(state):
        parts = tuple(to_group(_runs(state, a, b), ls) for (a, b), (ls, _) in zip(bounds, groups))

        def body(ps, _):
            outs = [step(p) for step, p in zip(steps, ps)]
            return tuple(s for s, _ in outs), tuple(m for _, m in outs)
        parts, ms = jax.lax.scan(body, parts, None, length=length)
        full = [from_group(p, _runs(state, a, b)) for p, (a, b) in zip(parts, bounds)]
        state = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *full)
        per_run = [jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), m) for m in ms]  # [n, R_g] -> [R_g, n]
        return state, _merge_metrics(per_run)
    return chunk
