"""The ``groups`` section: the paper's comparison's learners as one union program or grouped."""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Dict, List, Sequence, Tuple

import jax

from experiments.bench.learner import learner_config, prefilled_state, synthetic_spec, variant_layout
from experiments.bench.sizes import Sizes, dims
from experiments.bench.timing import measure, rate_row
from foda_jax import train
from foda_jax.agent import Agent, build, compiler_options
from foda_jax.config import LEARNERS, hyper_for
from foda_jax.runner.groups import run_groups
from foda_jax.runner.spec import stack_hypers

COMPARISON = ("sac", "lfiw", "remert", "foda")  # the paper's comparison: the union program's methods


def comparison_groups(runs_per_method: int, grouped: bool) -> List[Tuple[frozenset, List[str]]]:
    """[(learners, its runs' methods)] in run order: the comparison's runs (``runs_per_method``
    of each method) as one group with the union of the methods' learners (as ``foda-compare``
    compiles them without run groups), or (``grouped``) as :func:`foda_jax.runner.groups.run_groups`
    splits them: sac | lfiw, remert | foda."""
    runs = [m for m in COMPARISON for _ in range(runs_per_method)]
    groups = run_groups(runs) if grouped else None
    if groups is None:
        return [(frozenset().union(*(LEARNERS[m] for m in COMPARISON)), runs)]
    out, lo = [], 0
    for learners, n in groups:
        out.append((learners, runs[lo:lo + n]))
        lo += n
    return out


def group_programs(agents: Sequence[Agent], n_updates: int):
    """(init, run) of several vmapped learners in ONE program, a tuple of states, one per agent.

    ``init(keys, hypers)``: per group, keys [R_g] and a stacked Hyper [R_g].
    ``run(states)`` runs ``n_updates`` learn steps of every group inside one
    ``lax.scan`` body (so XLA may overlap the groups' independent kernels),
    the last step with metrics (``train_metrics="last"``); donates its input.
    """
    def init(keys, hypers):
        return tuple(jax.vmap(functools.partial(prefilled_state, a))(k, h) for a, k, h in zip(agents, keys, hypers))

    def step(states, check):
        return tuple(jax.vmap(lambda s, a=a: train.learn(a, s, s.env.t, check))(st) for a, st in zip(agents, states))

    def run(states):
        states = jax.lax.scan(lambda c, _: (tuple(s for s, _ in step(c, False)), None),
                              states, None, length=n_updates - 1)[0]
        out = step(states, True)
        return tuple(s for s, _ in out), tuple(m for _, m in out)
    return jax.jit(init), jax.jit(run, donate_argnums=0, compiler_options=compiler_options(agents[0].layout))


def groups_name(runs_per_method: int, grouped: bool) -> str:
    """The groups section's row name, e.g. ``comparison x20 seeds grouped``."""
    return f"comparison x{runs_per_method * len(COMPARISON)} seeds " + ("grouped" if grouped else "union")


def bench_groups(sz: Sizes, repeats: int, runs_per_method: int, grouped: bool) -> Dict[str, Any]:
    """updates/s summed over the comparison's runs (sac, lfiw, remert, foda x ``runs_per_method``):
    the learner alone, 256x256-wide (``sz.hiddens[0]``), metrics of the last update, either as
    one union program or grouped by auxiliary networks (:func:`comparison_groups`)."""
    groups = comparison_groups(runs_per_method, grouped)
    agents = [build(dataclasses.replace(learner_config(ms[-1], sz.hiddens[0], sz, sz.seed_buffer, "last"),
                                        learners=ls), synthetic_spec(), variant_layout("last")) for ls, ms in groups]
    init, run = group_programs(agents, sz.seed_updates_per_call)
    key = jax.random.PRNGKey(0)
    keys = [jax.random.split(jax.random.fold_in(key, g), len(ms)) for g, (_, ms) in enumerate(groups)]
    hypers = [stack_hypers([hyper_for(m) for m in ms]) for _, ms in groups]
    states, first, times = measure(run, init(keys, hypers), repeats)
    del states
    runs = runs_per_method * len(COMPARISON)
    settings = dict(groups=" | ".join(f"{','.join(dict.fromkeys(ms))} x{len(ms)} ({','.join(sorted(ls)) or '-'})"
                                      for ls, ms in groups),
                    hidden=dims(sz.hiddens[0]), batch=sz.batch, buffer=sz.seed_buffer,
                    updates_per_call=sz.seed_updates_per_call, seeds=runs,
                    concurrent_kernels=agents[0].layout.concurrent_kernels)
    row = rate_row("groups", groups_name(runs_per_method, grouped), settings, sz.seed_updates_per_call * runs,
                   "updates/s", first, times, run)
    row["per_seed"] = row["value"] / runs
    return row
