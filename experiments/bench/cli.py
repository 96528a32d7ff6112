"""Throughput benchmark of the learner, the simulators and training end to end.

``python -m experiments.bench [--quick] [--out DIR] [--sections S ...]``

Sections (see docs/performance.md):

* ``updates``: updates/s of the jitted learning step alone (a ``lax.scan`` of
  :func:`foda_jax.train.learn` over a pre-filled buffer) per method and
  network width, on a synthetic EnvSpec with cheetah-run's dims (17/6);
* ``seeds``: the same step vmapped over 1..128 seeds (aggregate, per seed);
* ``sim``: the wrapped ``batch_step`` alone, zero actions, in a scan (at
  the most envs also with uniform random actions, and the adapter alone);
* ``e2e``: env-steps/s of the scan loop's jitted, vmapped chunk
  (``make_chunk``: act + step + insert + learn) at two update ratios;
* ``peer``: Brax's own SAC trainer on the same env and sizes;
* ``host``: MetaWorld's host-stepped vector env alone (``HostVecEnv``,
  random actions), the ceiling of :mod:`foda_jax.host_loop`'s collection.

Every timed function is called twice untimed (compile + one warm run), then
``--repeats`` times under ``jax.block_until_ready``; rows report the median
(and min/max), the first call's wall time (compile included) and the jit
cache size (1 = no retracing). ``DIR/bench.json`` is rewritten after every
row (with a provisional ``DIR/bench.md``), and the finished run writes the
final ``DIR/bench.md``. Each section has a time
budget; a row is skipped (and marked so) once its section or the whole run
would overrun.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import gc
import json
import math
import os
import platform
import statistics
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp

from foda_jax import layout as layouts
from foda_jax import replay, train
from foda_jax.agent import Agent, build, compiler_options
from foda_jax.config import LEARNERS, METHODS, Config, hyper_for
from foda_jax.envs import wrapper
from foda_jax.envs.base import EnvSpec
from foda_jax.flags import HelpFormatter, task_name
from foda_jax.layout import Layout
from foda_jax.runner import compile_cache
from foda_jax.runner.groups import run_groups
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers

SECTIONS = ("updates", "seeds", "groups", "sim", "e2e", "peer", "host")
BENCH_METHODS = ("sac", "lfiw", "foda", "remert", "remern")
# Seconds per section (full mode) and the first row's expected cost, used to
# skip a row that would overrun before any row of that section has run.
BUDGETS = {"updates": 90.0, "seeds": 60.0, "groups": 60.0, "sim": 70.0, "e2e": 170.0, "peer": 120.0, "host": 40.0}
FIRST_ROW_ESTIMATE = {"updates": 5.0, "seeds": 5.0, "groups": 10.0, "sim": 10.0, "e2e": 20.0, "peer": 45.0, "host": 5.0}
QUICK_BUDGETS = {s: 600.0 for s in SECTIONS}  # quick mode: never skip a row
MAX_SECONDS = 510.0  # whole run (full mode): stops before 9 minutes
SYNTH_OBS, SYNTH_ACT, SYNTH_EPISODE = 17, 6, 1000  # cheetah-run's dims


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Every size the sections use; ``FULL`` on the GPU, ``QUICK`` on a CPU."""

    hiddens: Tuple[Tuple[int, ...], ...] = ((256, 256), (1024, 1024))
    batch: int = 256
    buffer: int = 1 << 20  # a multiple of every env count
    fast: int = 10_000
    updates_per_call: int = 500  # learn steps per timed call (updates section)
    seed_counts: Tuple[int, ...] = (1, 8, 32, 128)
    seed_methods: Tuple[str, ...] = ("foda", "sac")
    seed_buffer: int = 1 << 17  # per seed (128 seeds x 2^17 slots fit one GPU)
    seed_updates_per_call: int = 200
    envs: Tuple[str, ...] = ("humanoid", "cheetah-run")
    env_counts: Tuple[int, ...] = (1, 16, 1024)  # sim rows
    e2e_counts: Tuple[int, ...] = (1, 16, 1024)  # e2e rows
    sim_steps: int = 300  # scan length per timed call, <= 16 envs
    sim_steps_big: int = 100  # ... for the largest env count
    e2e_work: int = 1000  # updates + 4 per iteration, per timed chunk (sets its length)
    e2e_max_iters: int = 300
    e2e_hidden: Tuple[int, ...] = (256, 256)
    peer_env: str = "humanoid"
    peer_envs: int = 16
    peer_steps_per_epoch: int = 100  # Brax training steps (of peer_envs env steps) per epoch
    peer_epochs: int = 4  # the first compiles and is dropped
    peer_prefill: int = 4096
    jit_init: bool = True  # False: build initial states eagerly (fewer compiles on a CPU)
    host_tasks: Tuple[str, ...] = ("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep", "hammer")
    host_envs: int = 16
    host_steps: int = 50  # host steps of all host_envs per timed call


FULL = Sizes()
QUICK = Sizes(hiddens=((16, 16),), batch=16, buffer=2048, fast=256, updates_per_call=20,
              seed_counts=(1, 4), seed_methods=("sac",), seed_buffer=1024, seed_updates_per_call=20,
              envs=("pendulum",), env_counts=(1, 4), e2e_counts=(4,), sim_steps=50, sim_steps_big=50, e2e_work=40,
              e2e_max_iters=30, e2e_hidden=(16, 16), jit_init=False,  # the peer is skipped
              host_tasks=("reach",), host_envs=2, host_steps=5)
# --quick --tiny (tests/test_bench.py): quick mode's rows with one hidden layer, which compile faster
TINY = dataclasses.replace(QUICK, hiddens=((16,),), e2e_hidden=(16,))


# ----------------------------------------------------------------------------- timing


def measure(fn: Callable, state: Any, repeats: int) -> Tuple[Any, float, List[float]]:
    """Call ``state = fn(state)[0]`` twice untimed, then ``repeats`` times timed.

    Returns (final state, wall seconds of the first call (compile included),
    the timed calls' seconds). Every call is waited for with
    ``jax.block_until_ready`` on its whole output.
    """
    t0 = time.perf_counter()
    state = jax.block_until_ready(fn(state))[0]
    first = time.perf_counter() - t0
    state = jax.block_until_ready(fn(state))[0]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state = jax.block_until_ready(fn(state))[0]
        times.append(time.perf_counter() - t0)
    return state, first, times


def cache_size(fn: Callable) -> Optional[int]:
    """Number of compiled variants in jitted ``fn``'s cache (1 = never retraced)."""
    try:
        return int(fn._cache_size())
    except AttributeError:  # not a jax.jit object
        return None


def rate_row(section: str, name: str, settings: Dict[str, Any], work: float, unit: str,
             first: float, times: Sequence[float], fn: Callable, **extra) -> Dict[str, Any]:
    """A result row: ``work`` units per timed call -> median / min / max rates."""
    med = statistics.median(times)
    row = dict(section=section, name=name, status="ok", unit=unit, value=work / med,
               min=work / max(times), max=work / min(times), median_s=med, times_s=list(times),
               first_call_s=first, cache_size=cache_size(fn), settings=settings)
    row.update(extra)
    if row["cache_size"] not in (None, 1):
        row["status"] = f"ok (RETRACED: {row['cache_size']} cache entries)"
    return row


# ----------------------------------------------------------------------------- the learner alone


def synthetic_spec(obs_dim: int = SYNTH_OBS, act_dim: int = SYNTH_ACT,
                   episode_length: int = SYNTH_EPISODE) -> EnvSpec:
    """A simulator-free EnvSpec with the given dims (never stepped by the learner)."""
    def reset(key):
        return jnp.zeros((), jnp.float32), jnp.zeros((obs_dim,), jnp.float32)

    def step(inner, action):
        return inner, jnp.zeros((obs_dim,), jnp.float32), jnp.zeros((), jnp.float32), jnp.zeros((), jnp.bool_)

    return EnvSpec("synthetic", obs_dim, act_dim, episode_length, reset, step, family="builtin")


def fill_replay(rs: replay.ReplayState, key: jax.Array, episode_length: int) -> replay.ReplayState:
    """Fill every slot of ``rs`` with random transitions of finished episodes.

    Observations and rewards are standard normal, actions uniform in [-1, 1],
    ``t`` counts 0..episode_length-1 (truncated at the end), 0.1 % terminate;
    every slot's episode length is known, so ReMERT's h is defined.
    """
    cap = replay.capacity(rs)
    k = jax.random.split(key, 7)
    d = rs.data
    t = jnp.arange(cap, dtype=jnp.int32) % episode_length
    data = d.replace(
        obs=jax.random.normal(k[0], d.obs.shape), next_obs=jax.random.normal(k[1], d.next_obs.shape),
        s0=jax.random.normal(k[2], d.s0.shape), action=jax.random.uniform(k[3], d.action.shape, minval=-1.0),
        reward=jax.random.normal(k[4], d.reward.shape), ret=10.0 * jax.random.normal(k[5], d.ret.shape),
        terminated=jax.random.uniform(k[6], d.terminated.shape) < 1e-3, truncated=t == episode_length - 1, t=t)
    return rs.replace(data=data, ep_len=jnp.full((cap,), episode_length, jnp.int32),
                      priority=jnp.ones((cap,), jnp.float32), env_id=jnp.zeros((cap,), jnp.int32),
                      pos=jnp.zeros((), jnp.int32), count=jnp.asarray(cap, jnp.int32))


# learner-row variants: row-name suffix -> Config and Layout overrides (the same maths, other kernels)
LEARNER_VARIANTS = {"": {}, "flat-adam": {"flat_adam": True}, "bf16": {"matmul_dtype": "bfloat16"},
                    "bf16 flat-adam": {"matmul_dtype": "bfloat16", "flat_adam": True},
                    "last": {"train_metrics": "last"},
                    "bf16 last": {"matmul_dtype": "bfloat16", "train_metrics": "last"},
                    "serial last": {"concurrent_kernels": False, "train_metrics": "last"}}
SEED_VARIANTS = ("bf16", "bf16 flat-adam")  # the seeds section's variant rows, at its largest count


def variant_fields(variant: str) -> Dict[str, Any]:
    """The Config fields of a :data:`LEARNER_VARIANTS` row (its Layout's: :func:`variant_layout`)."""
    return {k: v for k, v in LEARNER_VARIANTS[variant].items() if k not in layouts.FIELDS}


def variant_layout(variant: str) -> Layout:
    """The resolved Layout of a :data:`LEARNER_VARIANTS` row: its overrides on top of the fields
    the CLI leaves to the backend (the command-buffer mode)."""
    over = {k: v for k, v in LEARNER_VARIANTS[variant].items() if k in layouts.FIELDS}
    return layouts.resolve(Layout(**{"concurrent_kernels": None, **over}))


def learner_config(method: str, hidden, sz: Sizes, buffer: int, variant: str = "") -> Config:
    """The Config of a learner-only row (one env: the buffer is filled directly)."""
    return Config(env="synthetic", method=method, hidden=tuple(hidden), batch_size=sz.batch,
                  buffer_size=buffer, fast_size=min(sz.fast, buffer), num_envs=1, warmup_steps=0,
                  **variant_fields(variant))


def learner_programs(agent: Agent, n_updates: int, seeds: Optional[int], jit_init: bool = True):
    """(init, run): prefilled-state init (jitted if ``jit_init``) and a jitted scan of learn steps.

    ``seeds=None``: one unbatched run; else both are vmapped over ``seeds`` runs.
    ``run(state) -> (state, metrics)`` runs ``n_updates`` steps and donates its input;
    its metrics are their mean, or the last step's where ``agent.layout.train_metrics`` is
    "last" (the steps before it then compute none, as in ``train.learn_many``).
    """
    def init(key):
        return prefilled_state(agent, key, hyper_for(agent.cfg.method))

    def run(st):
        if agent.layout.train_metrics == "last":
            return train.learn(agent, train.learn_quietly(agent, st, st.env.t, n_updates - 1), st.env.t)
        st, ms = train.learn_steps(agent, st, st.env.t, n_updates)
        return st, jax.tree_util.tree_map(lambda x: jnp.mean(x, 0), ms)

    options = compiler_options(agent.layout)
    if seeds is None:
        return (jax.jit(init) if jit_init else eager(init)), jax.jit(run, donate_argnums=0, compiler_options=options)
    run = jax.jit(jax.vmap(run), donate_argnums=0, compiler_options=options)
    if jit_init:
        return jax.jit(jax.vmap(init)), run
    return (lambda keys: stack_runs(eager(init)(keys[0]), keys)), run


def prefilled_state(agent: Agent, key: jax.Array, hyper) -> train.TrainState:
    """One run's initial state (Hyper point ``hyper``) with its buffer filled by :func:`fill_replay`."""
    k1, k2 = jax.random.split(key)
    st = train.init_state(agent, k1, hyper)
    return st.replace(replay=fill_replay(st.replay, k2, agent.spec.episode_length))


# ----------------------------------------------------------------------------- groups section

COMPARISON = ("sac", "lfiw", "remert", "foda")  # the paper's comparison: the union program's methods


def comparison_groups(runs_per_method: int, grouped: bool) -> List[Tuple[frozenset, List[str]]]:
    """[(learners, its runs' methods)] in run order: the comparison's runs (``runs_per_method``
    of each method) as one group with the union of the methods' learners (as ``experiments.compare``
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
                    hidden=_dims(sz.hiddens[0]), batch=sz.batch, buffer=sz.seed_buffer,
                    updates_per_call=sz.seed_updates_per_call, seeds=runs,
                    concurrent_kernels=agents[0].layout.concurrent_kernels)
    row = rate_row("groups", groups_name(runs_per_method, grouped), settings, sz.seed_updates_per_call * runs,
                   "updates/s", first, times, run)
    row["per_seed"] = row["value"] / runs
    return row


def eager(fn: Callable) -> Callable:
    """``fn`` run op by op, its outputs copied so no two leaves share a buffer (donation-safe)."""
    def run(*args):
        return jax.tree_util.tree_map(lambda x: x.copy(), fn(*args))
    return run


def stack_runs(state: train.TrainState, keys: jax.Array) -> train.TrainState:
    """``len(keys)`` copies of one run's state along a new leading axis, each with its own key.

    A cheap stand-in for a vmapped init when initial states are built eagerly
    (quick mode): throughput does not depend on the initial weights.
    """
    n = keys.shape[0]
    runs = jax.tree_util.tree_map(lambda x: jnp.stack([x] * n), state)
    return runs.replace(key=jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))


def bench_learner(section: str, method: str, hidden, sz: Sizes, repeats: int,
                  seeds: Optional[int] = None, variant: str = "") -> Dict[str, Any]:
    """One row of ``updates`` (seeds=None) or ``seeds``: updates/s of learn alone.

    ``variant``: a key of ``LEARNER_VARIANTS`` ("flat-adam": Adam over raveled
    parameters; "bf16": bf16 matmuls). The row also reports XLA's count of
    floating-point operations per update and the rate it implies.
    """
    buffer = sz.buffer if seeds is None else sz.seed_buffer
    n = sz.updates_per_call if seeds is None else sz.seed_updates_per_call
    cfg = learner_config(method, hidden, sz, buffer, variant)
    agent = build(cfg, synthetic_spec(), variant_layout(variant))
    init, run = learner_programs(agent, n, seeds, sz.jit_init)
    key = jax.random.PRNGKey(0)
    state = init(key if seeds is None else jax.random.split(key, seeds))
    flops = program_flops(one_update_program(agent, seeds), state)
    state, first, times = measure(run, state, repeats)
    del state
    runs = 1 if seeds is None else seeds
    settings = dict(method=method, hidden=_dims(hidden), batch=sz.batch, buffer=buffer,
                    obs_act=f"{SYNTH_OBS}/{SYNTH_ACT} (synthetic, cheetah-run dims)",
                    updates_per_call=n, seeds=runs, vmapped=seeds is not None, flat_adam=agent.layout.flat_adam,
                    matmul_dtype=cfg.matmul_dtype,
                    concurrent_kernels=agent.layout.concurrent_kernels)
    row = rate_row(section, learner_name(method, hidden, seeds, variant), settings, n * runs, "updates/s", first, times, run)
    row["per_seed"] = row["value"] / runs
    if flops is not None and row.get("value"):
        row["gflop_per_update"] = flops / runs / 1e9
        row["tflop_per_s"] = row["gflop_per_update"] * row["value"] / 1e3
    return row


def learner_name(method: str, hidden, seeds: Optional[int] = None, variant: str = "") -> str:
    """The row name of a learner row, e.g. ``foda 256x256 x32 seeds bf16``."""
    return f"{method} {_dims(hidden)}" + ("" if seeds is None else f" x{seeds} seeds") + (
        f" {variant}" if variant else "")


def one_update_program(agent: Agent, seeds: Optional[int]) -> Callable:
    """jit of ONE ``learn`` step (vmapped over runs if ``seeds``), no loop: what the flop count reads.

    XLA's cost analysis counts a ``while`` body once whatever its trip count,
    so the timed scan's count would be wrong by its length; a loop-free
    program's count is exact. It costs one more compile
    per learner row (of one update: seconds), outside the timed calls.
    """
    def one(st):
        return train.learn(agent, st, st.env.t)
    return jax.jit(one if seeds is None else jax.vmap(one))


def program_flops(fn: Callable, *args) -> Optional[float]:
    """XLA's floating-point operation count of one call of jitted ``fn`` (None if unavailable).

    From ``fn.lower(*args).compile().cost_analysis()`` (compiles ``fn``);
    give it a loop-free program (:func:`one_update_program`).
    """
    try:
        cost = fn.lower(*args).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        flops = float(cost.get("flops", 0.0))
        return flops if flops > 0 else None
    except Exception:  # noqa: BLE001 - a missing cost model must not lose the row
        return None


# ----------------------------------------------------------------------------- simulators


class SpecCache:
    """Builds each simulator's EnvSpec once (model loading is slow) and reuses it."""

    def __init__(self):
        self._specs: Dict[str, EnvSpec] = {}

    def get(self, name: str) -> EnvSpec:
        """The EnvSpec of ``name`` (Brax envs on the mjx backend)."""
        if name not in self._specs:
            from foda_jax import envs
            from foda_jax.envs import sim_names

            kw = {"backend": "mjx"} if name in sim_names.BRAX else {}
            self._specs[name] = envs.make(name, **kw)
        return self._specs[name]


# sim row variants: zero actions through the wrapper, uniform random actions
# through the wrapper, zero actions through the adapter alone (no wrapper)
SIM_VARIANTS = ("plain", "uniform", "raw")


def sim_name(env: str, num_envs: int, variant: str = "plain") -> str:
    """The row name of a ``sim`` row, e.g. ``humanoid n=1024 uniform`` (plain rows: no suffix)."""
    return f"{env} n={num_envs}" + ("" if variant == "plain" else f" {variant}")


def sim_body(spec: EnvSpec, num_envs: int, variant: str) -> Callable:
    """The scan body of a ``sim`` row: ``(state, reward total [], key) -> same``, one step of all envs.

    ``state`` is the wrapper's batched EnvState (``plain``, ``uniform``) or
    the adapter's own batched inner state (``raw``); actions are
    [num_envs, act_dim], zeros, or for ``uniform`` drawn uniform in [-1, 1]
    fresh each step from the carried key (the key is untouched otherwise).
    """
    if variant not in SIM_VARIANTS:
        raise ValueError(f"unknown sim variant {variant!r}; valid: {', '.join(SIM_VARIANTS)}")
    zeros = jnp.zeros((num_envs, spec.act_dim), jnp.float32)
    raw_step = jax.vmap(spec.step)

    def body(c, _):
        es, total, key = c
        if variant == "raw":
            inner, _, reward, _ = raw_step(es, zeros)
            return (inner, total + jnp.sum(reward), key), None
        actions = zeros
        if variant == "uniform":
            key, k = jax.random.split(key)
            actions = jax.random.uniform(k, zeros.shape, jnp.float32, minval=-1.0, maxval=1.0)
        es, tr = wrapper.batch_step(spec, es, actions)
        return (es, total + jnp.sum(tr.reward), key), None
    return body


def bench_sim(env: str, num_envs: int, sz: Sizes, repeats: int, specs: SpecCache,
              variant: str = "plain") -> Dict[str, Any]:
    """One ``sim`` row: env-steps/s of ``num_envs`` envs stepped in a jitted scan.

    ``variant`` (:data:`SIM_VARIANTS`): ``plain`` times the wrapped
    batch_step with zero actions; ``uniform`` the same with actions drawn
    uniform in [-1, 1] each step (policy-like actions: MJX's solvers iterate
    to a tolerance, so zero actions can be cheaper); ``raw`` the family
    adapter's own ``step`` vmapped over envs with zero actions, without the
    shared wrapper (no auto-reset, no t / C_t / s0 bookkeeping; finished
    episodes just keep stepping): its gap to ``plain`` is the wrapper's cost,
    mostly the reset it computes every step.
    """
    spec = specs.get(env)
    steps = sz.sim_steps_big if num_envs >= max(sz.env_counts) else sz.sim_steps
    body = sim_body(spec, num_envs, variant)
    run = jax.jit(lambda carry: jax.lax.scan(body, carry, None, length=steps), donate_argnums=0)
    es = jax.jit(lambda k: wrapper.batch_reset(spec, k, num_envs))(jax.random.PRNGKey(0))
    raw = variant == "raw"
    carry = (es.inner if raw else es, jnp.zeros((), jnp.float32), jax.random.PRNGKey(1))
    _, first, times = measure(run, carry, repeats)
    settings = dict(env=env, family=spec.family, num_envs=num_envs, steps_per_call=steps,
                    action="uniform [-1,1]" if variant == "uniform" else "zeros",
                    obs_act=f"{spec.obs_dim}/{spec.act_dim}",
                    wrapper="none (adapter step only)" if raw else "shared (auto-reset + bookkeeping)")
    return rate_row("sim", sim_name(env, num_envs, variant), settings, steps * num_envs,
                    "env-steps/s", first, times, run)


def bench_host(task: str, sz: Sizes, repeats: int) -> Dict[str, Any]:
    """One ``host`` row: env-steps/s of MetaWorld's ``HostVecEnv`` (CPU MuJoCo), random actions.

    Each timed call is ``sz.host_steps`` steps of all ``sz.host_envs`` envs,
    with the episode bookkeeping and resets the host loop uses; no JAX.
    """
    import numpy as np

    try:
        from foda_jax.envs.metaworld_env import HostVecEnv
        env = HostVecEnv(task, sz.host_envs, 0)
    except ImportError as e:
        return dict(section="host", name=f"{task} n={sz.host_envs}", status=f"skipped: {e}")
    env.reset()
    rng = np.random.default_rng(0)

    def call(_):
        for _ in range(sz.host_steps):
            env.step(rng.uniform(-1, 1, (sz.host_envs, env.act_dim)).astype(np.float32))
        return (None,)

    _, first, times = measure(call, None, repeats)
    settings = dict(env=task, family="host", num_envs=sz.host_envs, steps_per_call=sz.host_steps,
                    action="uniform random", obs_act=f"{env.obs_dim}/{env.act_dim}", cpus=os.cpu_count())
    row = rate_row("host", f"{task} n={sz.host_envs}", settings, sz.host_steps * sz.host_envs,
                   "env-steps/s", first, times, call)
    row["us_per_env_step"] = 1e6 * statistics.median(times) / (sz.host_steps * sz.host_envs)
    return row


# ----------------------------------------------------------------------------- end to end


def e2e_plan(sz: Sizes, method: str = "sac", variant: str = "") -> List[Dict[str, Any]]:
    """The e2e rows, most informative first (the peer comparison's row leads).

    ``variant``: a key of ``LEARNER_VARIANTS`` applied to every row (its
    name ends with it; not compared with the peer).

    Two update ratios per env count: ``updates_per_step = 1`` (one gradient
    update per env step) and ``1/num_envs`` (one update per iteration of all
    envs; the same as the first at one env, so not repeated). The peer's
    setting also gets a ``steady`` row (the plain chunk compiled without the
    warm-up test, ``train.make_chunk``'s "learning" phase, which the scan
    loop runs when warm-up ends at a chunk boundary) and a ``run-vmap``
    row: the same chunk compiled through the run vmap (as a program of many
    runs is; the scan loop runs one run without it), which prices the vmap
    over a run axis of size 1. Run order: the peer's setting plain, steady,
    run-vmap, then the rest.
    """
    plan = []
    for env in sz.envs:
        for n in sz.e2e_counts:
            plain = dict(env=env, num_envs=n, ratio="1", ups=1.0, method=method, variant=variant)
            plan.append(plain)
            if env == sz.peer_env and n == sz.peer_envs:
                plan.append(dict(plain, steady=True))  # no warm-up test compiled
                plan.append(dict(plain, vmapped=True))  # the same chunk through the run vmap
            if n > 1:
                plan.append(dict(env=env, num_envs=n, ratio=f"1/{n}", ups=1.0 / n, method=method, variant=variant))
    return sorted(plan, key=lambda p: (_e2e_tier(p, sz), sz.envs.index(p["env"]), p["num_envs"]))


def _e2e_tier(p: Dict[str, Any], sz: Sizes) -> int:
    """Run order of an e2e row: 0 = the peer comparison's, then its steady and run-vmap
    rows (1, 2), then many envs at the low ratio, ..."""
    n, one = p["num_envs"], p["ratio"] == "1"
    if p["env"] == sz.peer_env and n == sz.peer_envs and one:
        return 2 if p.get("vmapped") else int(bool(p.get("steady")))
    big, small = max(sz.e2e_counts), min(sz.e2e_counts)
    if n == big and not one:
        return 6
    if n == small:
        return 7
    return 8 if one and n != big else 9


def e2e_config(p: Dict[str, Any], sz: Sizes) -> Tuple[Config, int]:
    """(Config, iterations per timed chunk) of one e2e row.

    The chunk length scales inversely with the work per iteration
    (updates + ~4 for the env step); warm-up ends within the first untimed chunk
    (a ``steady`` row: with it, so that chunk is all warm-up).
    ``p["variant"]`` is a ``LEARNER_VARIANTS`` key.
    """
    n = p["num_envs"]
    probe = Config(num_envs=n, updates_per_step=p["ups"])
    iters = max(2, min(sz.e2e_max_iters, round(sz.e2e_work / (probe.updates_per_iter + 4))))
    warmup = n * (iters if p.get("steady") else max(1, min(iters // 2, math.ceil(sz.batch / n))))
    cfg = Config(env=p["env"], method=p["method"], num_envs=n, updates_per_step=p["ups"],
                 warmup_steps=warmup, batch_size=sz.batch, buffer_size=sz.buffer,
                 fast_size=min(sz.fast, sz.buffer), hidden=tuple(sz.e2e_hidden),
                 **variant_fields(p.get("variant", "")))
    return cfg, iters


def e2e_name(p: Dict[str, Any]) -> str:
    """The row name of an e2e plan entry, e.g. ``humanoid n=16 ups=1 steady``."""
    return (f"{p['env']} n={p['num_envs']} ups={p['ratio']}" + (" steady" if p.get("steady") else "")
            + (f" {p['variant']}" if p.get("variant") else "")
            + (" run-vmap" if p.get("vmapped") else ""))


def vmapped_chunk(agent: Agent, iters: int) -> Callable:
    """The scan loop's chunk for one run compiled through the run vmap (as a program of many
    runs is; ``Programs`` runs a single run without it).

    Takes and returns the scan loop's run-stacked state (leading axis of 1), so
    it times against ``Programs.chunk`` on the same state; donated.
    """
    fn = jax.vmap(train.make_chunk(agent, iters, train.RUN_AXIS), axis_name=train.RUN_AXIS)
    return jax.jit(fn, donate_argnums=0)


def bench_e2e(p: Dict[str, Any], sz: Sizes, repeats: int, specs: SpecCache) -> Dict[str, Any]:
    """One ``e2e`` row: env-steps/s of the scan loop's jitted chunk (one run, vmapped as in training).

    A ``steady`` row first runs one warm-up-only chunk (untimed, its wall in
    ``warmup_chunk_s``), then times the learning-only chunk (the scan loop's
    when warm-up ends at a chunk boundary); the other rows time the chunk
    with the warm-up test (the scan loop's when it ends inside one).
    """
    cfg, iters = e2e_config(p, sz)
    agent = build(cfg, specs.get(cfg.env), variant_layout(p.get("variant", "")))
    progs = Programs(agent, iters, eval_episodes=1)
    chunk = (vmapped_chunk(agent, iters) if p.get("vmapped") else
             progs.chunk_of(iters, "learning") if p.get("steady") else progs.chunk)
    keys = jax.random.PRNGKey(0)[None]
    hypers = stack_hypers([hyper_for(cfg.method)])
    if sz.jit_init:
        state = progs.init(keys, hypers)
    else:
        state = stack_runs(eager(lambda: train.init_state(agent, keys[0], hyper_for(cfg.method)))(), keys)
    extra = {}
    if p.get("steady"):
        t0 = time.perf_counter()
        state = jax.block_until_ready(progs.chunk_of(iters, "warmup")(state))[0]
        extra["warmup_chunk_s"] = time.perf_counter() - t0
    state, first, times = measure(chunk, state, repeats)
    timed_from = (int(jnp.ravel(state.step)[0]) - repeats * iters) * cfg.num_envs
    learning = timed_from >= cfg.warmup_steps
    del state
    steps = iters * cfg.num_envs
    settings = dict(env=cfg.env, method=cfg.method, num_envs=cfg.num_envs, updates_per_step=p["ratio"],
                    updates_per_iter=cfg.updates_per_iter, hidden=_dims(cfg.hidden), batch=cfg.batch_size,
                    buffer=cfg.buffer_size, warmup_steps=cfg.warmup_steps, iters_per_chunk=iters,
                    env_steps_per_chunk=steps, runs=1, run_vmap=bool(p.get("vmapped", False)),
                    matmul_dtype=cfg.matmul_dtype, flat_adam=agent.layout.flat_adam,
                    chunk_phase="learning" if p.get("steady") else "any")
    name = e2e_name(p)
    row = rate_row("e2e", name, settings, steps, "env-steps/s", first, times, chunk,
                   learning_in_timed_window=bool(learning), timed_from_env_step=timed_from, **extra)
    row["updates_per_s"] = row["value"] * cfg.updates_per_iter / cfg.num_envs
    if not learning:
        row["status"] = "ok (WARNING: warm-up not over before timing)"
    return row


def _dims(hidden) -> str:
    return "x".join(str(h) for h in hidden)


# ----------------------------------------------------------------------------- Brax's SAC (the peer)


def install_device_put_replicated_shim() -> bool:
    """Give JAX back ``jax.device_put_replicated`` (removed upstream) for brax 0.14.2.

    Only when the attribute is missing; single device only (the peer runs
    with ``max_devices_per_host=1``). Returns whether the shim was installed.
    """
    if hasattr(jax, "device_put_replicated"):
        return False

    def device_put_replicated(x, devices):
        if len(devices) != 1:
            raise NotImplementedError("the bench's device_put_replicated shim supports one device")
        stacked = jax.tree_util.tree_map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        return jax.device_put(stacked, devices[0])

    jax.device_put_replicated = device_put_replicated
    return True


def peer_settings(sz: Sizes, repeats: int) -> Dict[str, Any]:
    """Keyword arguments of ``brax.training.agents.sac.train`` (minus env and callbacks)."""
    epochs = max(sz.peer_epochs, repeats + 1)
    steps = sz.peer_prefill + epochs * sz.peer_steps_per_epoch * sz.peer_envs
    return dict(num_timesteps=steps, episode_length=1000, num_envs=sz.peer_envs,
                num_eval_envs=sz.peer_envs, learning_rate=3e-4, discounting=0.99, seed=0,
                batch_size=sz.batch, num_evals=epochs + 1, normalize_observations=False,
                max_devices_per_host=1, tau=0.005, min_replay_size=sz.peer_prefill,
                max_replay_size=sz.buffer, grad_updates_per_step=sz.peer_envs, deterministic_eval=True)


def bench_peer(sz: Sizes, repeats: int, after_epoch: Optional[Callable[[], None]] = None) -> Dict[str, Any]:
    """The ``peer`` row: Brax SAC's env-steps/s (its per-epoch ``training/sps``).

    The first training epoch compiles and is dropped; the others are the
    timed repeats. Brax's sps excludes its evaluations and the prefill.
    ``after_epoch()``, if given, runs after each training epoch and its
    evaluation (from Brax's progress callback, outside its timing), the
    compiling epoch's included.
    """
    from brax import envs as brax_envs
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    from foda_jax.envs.adapters import patch_clip_kwargs

    shim = install_device_put_replicated_shim()
    env = brax_envs.get_environment(sz.peer_env, backend="mjx")
    patch_clip_kwargs()
    kw = peer_settings(sz, repeats)
    sps: List[float] = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
            if after_epoch is not None:
                after_epoch()

    factory = functools.partial(sac_networks.make_sac_networks, hidden_layer_sizes=tuple(sz.e2e_hidden))
    brax_sac.train(environment=env, network_factory=factory, progress_fn=progress, **kw)
    per_epoch = sz.peer_steps_per_epoch * sz.peer_envs
    times = [per_epoch / s for s in sps[1:]]
    settings = dict(trainer="brax.training.agents.sac.train", env=sz.peer_env, backend="mjx",
                    hidden=_dims(sz.e2e_hidden), env_steps_per_epoch=per_epoch, epochs_timed=len(times),
                    device_put_replicated_shim=shim, **kw)
    row = rate_row("peer", f"brax-sac {sz.peer_env} n={sz.peer_envs} ups=1", settings, per_epoch,
                   "env-steps/s", per_epoch / sps[0], times, None)
    row["cache_size"] = None
    return row


# ----------------------------------------------------------------------------- budget and report


class Budget:
    """Per-section time budgets plus a limit on the whole run.

    A row is skipped when the time left (in its section, or overall) is less
    than the expected cost of a row: the last row of that section, or
    ``estimates[section]`` for its first.
    """

    def __init__(self, budgets: Dict[str, float], max_seconds: float, estimates: Dict[str, float]):
        self.budgets, self.max_seconds, self.estimates = budgets, max_seconds, estimates
        self.t0 = time.perf_counter()
        self.started: Dict[str, float] = {}
        self.last: Dict[str, float] = {}

    def start(self, section: str) -> None:
        """Mark the start of ``section``."""
        self.started[section] = time.perf_counter()

    def refuse(self, section: str) -> Optional[str]:
        """Why the next row of ``section`` must be skipped, or None if it may run."""
        now = time.perf_counter()
        need = self.last.get(section, self.estimates.get(section, 0.0))
        left = self.budgets[section] - (now - self.started[section])
        if left <= 0 or left < need:
            return f"skipped: section budget {self.budgets[section]:.0f}s (next row ~{need:.0f}s)"
        if self.max_seconds - (now - self.t0) < need:
            return f"skipped: run limit {self.max_seconds:.0f}s (next row ~{need:.0f}s)"
        return None

    def done(self, section: str, seconds: float) -> None:
        """Record that a row of ``section`` took ``seconds``."""
        self.last[section] = seconds


class Report:
    """Collects rows, prints each as it lands, rewrites ``bench.json`` every time."""

    def __init__(self, out_dir: str, meta: Dict[str, Any]):
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir, self.meta = out_dir, meta
        self.rows: List[Dict[str, Any]] = []
        self.sections: Dict[str, Dict[str, float]] = {}
        self.comparison: Dict[str, Any] = {}

    def add(self, row: Dict[str, Any]) -> None:
        """Append ``row``, print it and save the JSON."""
        self.rows.append(row)
        print(f"[{row['section']}] {row['name']}: {_fmt_value(row)} {row.get('unit', '')} "
              f"({row['status']})", flush=True)
        self.save()

    def save(self) -> str:
        """Write ``bench.json`` and a provisional ``bench.md`` (so a killed run keeps a table); returns the JSON's path."""
        path = os.path.join(self.out_dir, "bench.json")
        with open(path, "w") as f:
            json.dump(dict(meta=self.meta, sections=self.sections, comparison=self.comparison,
                           rows=self.rows), f, indent=1, default=str)
        with open(os.path.join(self.out_dir, "bench.md"), "w") as f:
            f.write(f"(in progress: {len(self.rows)} rows so far; the finished run rewrites this file)\n\n"
                    + self.table() + "\n")
        return path

    def table(self) -> str:
        """The rows as a Markdown table (settings in the last column)."""
        head = ("section", "row", "value", "unit", "min..max", "extra", "1st call s", "jit cache",
                "status", "settings")
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for r in self.rows:
            ok = r["status"].startswith("ok")
            spread = f"{r['min']:,.0f}..{r['max']:,.0f}" if ok else ""
            first = f"{r['first_call_s']:.1f}" if ok and r.get("first_call_s") is not None else ""
            cache = "" if not ok else "n/a" if r.get("cache_size") is None else str(r["cache_size"])
            cells = (r["section"], r["name"], _fmt_value(r), r.get("unit", ""), spread, _extra(r), first,
                     cache, r["status"], _fmt_settings(r.get("settings", {})))
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)


def _fmt_value(row: Dict[str, Any]) -> str:
    return f"{row['value']:,.0f}" if row["status"].startswith("ok") else "-"


def _extra(row: Dict[str, Any]) -> str:
    if not row["status"].startswith("ok"):
        return ""
    flops = f"{row['gflop_per_update']:.3g} GFLOP/update, {row['tflop_per_s']:.3g} TFLOP/s" \
        if "tflop_per_s" in row else ""
    if row["section"] in ("seeds", "groups"):
        return f"per seed {row['per_seed']:,.0f} updates/s" + (f"; {flops}" if flops else "")
    if row["section"] == "updates":
        return flops
    if row["section"] == "e2e":
        return f"{row['updates_per_s']:,.0f} updates/s"
    return ""


def _fmt_settings(settings: Dict[str, Any]) -> str:
    return " ".join(f"{k}={v}" for k, v in settings.items()).replace("|", "/")


# ----------------------------------------------------------------------------- sections


@dataclasses.dataclass
class Ctx:
    """What every section needs: sizes, options, budget, report, env specs."""

    sz: Sizes
    repeats: int
    quick: bool
    methods: Tuple[str, ...]
    e2e_method: str
    budget: Budget
    report: Report
    specs: SpecCache
    e2e_variant: str = ""
    seed_variants: Tuple[str, ...] = SEED_VARIANTS


def run_rows(ctx: Ctx, section: str, items: Sequence[Tuple[str, Callable[[], Dict[str, Any]]]]) -> None:
    """Run each (name, thunk) of ``section`` within its budget; errors become rows."""
    ctx.budget.start(section)
    t0 = time.perf_counter()
    for name, thunk in items:
        reason = ctx.budget.refuse(section)
        if reason is not None:
            ctx.report.add(dict(section=section, name=name, status=reason))
            continue
        t, cpu = time.perf_counter(), time.process_time()
        try:
            row = thunk()
        except Exception as e:  # one failing row must not lose the others
            row = dict(section=section, name=name, status=f"error: {type(e).__name__}: {str(e)[:300]}")
        row["row_wall_s"] = time.perf_counter() - t
        row["row_cpu_s"] = time.process_time() - cpu  # host CPU (compiles), for budgeting
        ctx.budget.done(section, row["row_wall_s"])
        ctx.report.add(row)
        gc.collect()
    ctx.report.sections[section] = dict(budget_s=ctx.budget.budgets[section],
                                        elapsed_s=time.perf_counter() - t0)


def learner_items(ctx: Ctx, section: str) -> List[Tuple[str, Callable[[], Dict[str, Any]]]]:
    """The rows of ``updates`` or ``seeds`` in run order, variants next to their plain row.

    updates: per width, each method, then FoDA's (or the last method's)
    variants: flat-adam at the first width, bf16 at every width. seeds:
    each seed method x seed count, then the first method's ``ctx.seed_variants``
    rows (default bf16 and bf16 flat-adam) at the largest count.
    """
    sz, rep = ctx.sz, ctx.repeats

    def item(m, h, seeds=None, variant=""):
        return learner_name(m, h, seeds, variant), functools.partial(bench_learner, section, m, h, sz, rep, seeds, variant)

    if section == "seeds":
        h, top = sz.hiddens[0], max(sz.seed_counts)
        return [item(m, h, n) for m in sz.seed_methods for n in sz.seed_counts] + [
            item(sz.seed_methods[0], h, top, v) for v in ctx.seed_variants]
    m = ctx.methods[-1] if "foda" not in ctx.methods else "foda"
    rows = []
    for i, h in enumerate(sz.hiddens):
        rows += [item(x, h) for x in ctx.methods]
        rows += [item(m, h, None, v) for v in (("flat-adam", "bf16") if i == 0 else ("bf16",))]
    return rows


def section_items(ctx: Ctx, section: str) -> List[Tuple[str, Callable[[], Dict[str, Any]]]]:
    """The (row name, thunk) list of ``section`` in run order."""
    sz, rep = ctx.sz, ctx.repeats
    if section in ("updates", "seeds"):
        return learner_items(ctx, section)
    if section == "groups":
        per = max(1, max(sz.seed_counts) // len(COMPARISON))
        return [(groups_name(per, g), functools.partial(bench_groups, sz, rep, per, g)) for g in (False, True)]
    if section == "sim":
        top = max(sz.env_counts)  # at the most envs also random actions and the adapter alone
        return [(sim_name(e, n, v), functools.partial(bench_sim, e, n, sz, rep, ctx.specs, v))
                for n in sorted(sz.env_counts, reverse=True) for e in sz.envs
                for v in (SIM_VARIANTS if n == top else ("plain",))]
    if section == "e2e":
        return [(e2e_name(p), functools.partial(bench_e2e, p, sz, rep, ctx.specs))
                for p in e2e_plan(sz, ctx.e2e_method, ctx.e2e_variant)]
    if section == "peer":
        name = f"brax-sac {sz.peer_env} n={sz.peer_envs} ups=1"
        if ctx.quick:
            return [(name, lambda: dict(section="peer", name=name, status=(
                "skipped: quick mode (Brax SAC on an MJX humanoid is not cheap on a CPU)")))]
        return [(name, functools.partial(bench_peer, sz, rep))]
    if section == "host":
        return [(f"{t} n={sz.host_envs}", functools.partial(bench_host, t, sz, rep)) for t in sz.host_tasks]
    raise ValueError(f"unknown section {section!r}")


def compare_peer(rows: Sequence[Dict[str, Any]], sz: Sizes, method: str) -> Dict[str, Any]:
    """ours/peer env-steps/s at the same settings (our e2e row vs the peer row), if both ran."""
    ours = [r for r in rows if r["section"] == "e2e" and r["status"].startswith("ok")
            and r["settings"]["env"] == sz.peer_env and r["settings"]["num_envs"] == sz.peer_envs
            and r["settings"]["updates_per_step"] == "1" and r["settings"]["method"] == method
            and not r["settings"].get("run_vmap", False)
            and r["settings"].get("chunk_phase", "any") == "any"
            and r["settings"].get("matmul_dtype", "float32") == "float32" and not r["settings"].get("flat_adam")]
    peer = [r for r in rows if r["section"] == "peer" and r["status"].startswith("ok")]
    if not ours or not peer:
        return {"status": "not available (needs the e2e row and the peer row)"}
    o, p = ours[0]["value"], peer[0]["value"]
    return dict(status="ok", ours=o, peer=p, ratio=o / p, ours_row=ours[0]["name"], peer_row=peer[0]["name"],
                settings=f"{sz.peer_env} mjx, {sz.peer_envs} envs, 1 update/env step, "
                         f"{_dims(sz.e2e_hidden)}, batch {sz.batch}, {method}")


# ----------------------------------------------------------------------------- CLI


def parser() -> argparse.ArgumentParser:
    """The command-line interface of ``python -m experiments.bench``."""
    p = argparse.ArgumentParser(prog="python -m experiments.bench", description=__doc__.split("\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--quick", action="store_true", help="CPU mode: tiny sizes, pendulum, no peer")
    p.add_argument("--tiny", action="store_true", help="with --quick: one hidden layer (the test's sizes)")
    p.add_argument("--out", default=os.path.join("results", "bench"), help="writes OUT/bench.json and bench.md")
    p.add_argument("--sections", nargs="+", default=list(SECTIONS),
                   help=f"any of {', '.join(SECTIONS)} (space or comma separated), run in this order")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per row (median reported)")
    p.add_argument("--budget", action="append", default=[], metavar="SECTION=SECONDS",
                   help="override a section's time budget")
    p.add_argument("--max-seconds", type=float, default=None,
                   help=f"limit on the whole run (default: {MAX_SECONDS:.0f}; quick: none)")
    p.add_argument("--methods", default=",".join(BENCH_METHODS), help="methods of the updates section")
    p.add_argument("--e2e-method", default="sac", help="method of the e2e rows")
    p.add_argument("--e2e-variant", default="", choices=list(LEARNER_VARIANTS),
                   help="learner variant of every e2e row (e.g. 'bf16 flat-adam')")
    p.add_argument("--seed-variants", type=_variants, default=SEED_VARIANTS,
                   help=f"learner variants of the seeds section's extra rows at its largest count, comma "
                        f"separated, '' for none (any of {', '.join(v for v in LEARNER_VARIANTS if v)})")
    p.add_argument("--seed-counts", type=_ints, default=None, help="seed counts of the seeds section, e.g. 1,8")
    p.add_argument("--env-counts", type=_ints, default=None, help="env counts of the sim and e2e rows, e.g. 16,1024")
    p.add_argument("--envs", default=None,
                   help="envs of the sim and e2e rows, comma separated (default: humanoid,cheetah-run)")
    p.add_argument("--only", default=None, metavar="NAME[,NAME]",
                   help="run only the rows of these exact names, e.g. 'humanoid n=16 ups=1,cheetah-run n=1024 uniform'")
    p.add_argument("--compile-cache", default=None, metavar="DIR",
                   help="persistent XLA compilation cache (speeds up a rerun; '1st call s' then shrinks)")
    return p


def _variants(text: str) -> Tuple[str, ...]:
    """'bf16,last' -> ('bf16', 'last'); each a key of LEARNER_VARIANTS."""
    vals = tuple(v.strip() for v in text.split(",") if v.strip())
    bad = [v for v in vals if v not in LEARNER_VARIANTS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown variant(s) {', '.join(bad)}; valid: "
                                         f"{', '.join(v for v in LEARNER_VARIANTS if v)}")
    return vals


def _ints(text: str) -> Tuple[int, ...]:
    """'1,8,32' -> (1, 8, 32); every entry positive."""
    try:
        vals = tuple(int(v) for v in text.split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or min(vals) <= 0:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return vals


def sizes_for(args: argparse.Namespace) -> Sizes:
    """QUICK (TINY with --tiny) or FULL, with the --seed-counts / --env-counts / --envs overrides applied."""
    sz = (TINY if args.tiny else QUICK) if args.quick else FULL
    if args.seed_counts:
        sz = dataclasses.replace(sz, seed_counts=args.seed_counts)
    if args.env_counts:
        sz = dataclasses.replace(sz, env_counts=args.env_counts, e2e_counts=args.env_counts)
    if args.envs:
        envs = tuple(task_name(e) for e in args.envs.split(",") if e)  # either spelling; ours from here on
        bad = [e for e in envs if e not in sz.envs]
        if bad or not envs:
            raise ValueError(f"unknown --envs {','.join(bad) or args.envs!r}; valid: {', '.join(sz.envs)}")
        sz = dataclasses.replace(sz, envs=envs)
    if any(sz.buffer % n for n in sz.e2e_counts):
        raise ValueError(f"env counts must divide the buffer size {sz.buffer}, got {sz.e2e_counts}")
    return sz


def parse_sections(values: Sequence[str]) -> List[str]:
    """Split space/comma lists into section names; ValueError on an unknown one."""
    out = [s for v in values for s in v.split(",") if s]
    bad = [s for s in out if s not in SECTIONS]
    if bad:
        raise ValueError(f"unknown section(s) {', '.join(bad)}; valid: {', '.join(SECTIONS)}")
    return out


def parse_budgets(base: Dict[str, float], items: Sequence[str]) -> Dict[str, float]:
    """``base`` with each SECTION=SECONDS override applied (ValueError if malformed)."""
    out = dict(base)
    for item in items:
        name, _, secs = item.partition("=")
        if name not in SECTIONS or not secs:
            raise ValueError(f"bad --budget {item!r}; use SECTION=SECONDS with SECTION in {', '.join(SECTIONS)}")
        out[name] = float(secs)
    return out


def environment_info(args: argparse.Namespace, sz: Sizes) -> Dict[str, Any]:
    """Versions, device and options, printed and stored in the JSON's meta."""
    from importlib import metadata

    def version(pkg):
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return None

    dev = jax.devices()[0]
    return dict(jax=jax.__version__, jaxlib=version("jaxlib"), brax=version("brax"),
                mujoco_mjx=version("mujoco-mjx"), playground=version("playground"),
                python=platform.python_version(), platform=dev.platform, device_kind=dev.device_kind,
                device_count=jax.device_count(),
                matmul_precision=str(getattr(jax.config, "jax_default_matmul_precision", None)),
                xla_flags=os.environ.get("XLA_FLAGS", ""), quick=args.quick, repeats=args.repeats,
                sizes=dataclasses.asdict(sz), started=time.strftime("%Y-%m-%d %H:%M:%S"))


def summary_text(report: Report) -> str:
    """Header line, the table, the ours/peer ratio and the shim note (bench.md's text)."""
    meta, cmp = report.meta, report.comparison
    head = (f"jax {meta['jax']}, device {meta['device_kind']} ({meta['platform']}), python {meta['python']}, "
            f"{'QUICK mode (tiny sizes)' if meta['quick'] else 'full sizes'}, {meta['started']}, "
            f"{meta.get('wall_s', 0):.0f} s")
    ratio = (f"ours/peer = {cmp['ratio']:.2f} ({cmp['ours']:,.0f} / {cmp['peer']:,.0f} env-steps/s; "
             f"{cmp['settings']})" if cmp.get("status") == "ok" else f"ours/peer: {cmp.get('status')}")
    notes = [ratio]
    if any(r.get("settings", {}).get("device_put_replicated_shim") for r in report.rows):
        notes.append("peer: jax.device_put_replicated is missing in this JAX; the bench installed a "
                     "single-device shim for brax")
    return "\n".join([head, "", report.table(), ""] + notes)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the selected sections; print the table; write OUT/bench.json and OUT/bench.md."""
    p = parser()
    args = p.parse_args(argv)
    methods = tuple(m for m in args.methods.split(",") if m)
    try:
        sections = parse_sections(args.sections)
        budgets = parse_budgets(QUICK_BUDGETS if args.quick else BUDGETS, args.budget)
        bad = [m for m in methods + (args.e2e_method,) if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {', '.join(bad)}; valid: {', '.join(METHODS)}")
        if args.repeats < 1:
            raise ValueError("--repeats must be >= 1")
        sz = sizes_for(args)
        if args.compile_cache:  # off unless asked: the '1st call s' column times the compile
            compile_cache.enable(args.compile_cache)
    except ValueError as e:
        p.error(str(e))  # exits 2
    limit = args.max_seconds if args.max_seconds is not None else (1e9 if args.quick else MAX_SECONDS)
    meta = environment_info(args, sz)
    meta.update(argv=list(argv) if argv is not None else sys.argv[1:], sections=sections, budgets_s=budgets,
                max_seconds=limit, compile_cache=args.compile_cache)
    print(f"jax {meta['jax']} on {meta['device_kind']} ({meta['platform']}), python {meta['python']}, "
          f"{'QUICK (tiny sizes)' if args.quick else 'full sizes'}; sections {', '.join(sections)}", flush=True)
    budget = Budget(budgets, limit, {} if args.quick else FIRST_ROW_ESTIMATE)
    ctx = Ctx(sz, args.repeats, args.quick, methods, args.e2e_method, budget, Report(args.out, meta), SpecCache(),
              args.e2e_variant, args.seed_variants)
    only = [t for t in (args.only or "").split(",") if t]
    items = {s: section_items(ctx, s) for s in sections}
    unknown = sorted(set(only) - {name for its in items.values() for name, _ in its})
    if unknown:
        p.error(f"--only: no row named {', '.join(map(repr, unknown))} in sections {', '.join(sections)}")
    for s in sections:
        run_rows(ctx, s, [it for it in items[s] if not only or it[0] in only])
    ctx.report.comparison = compare_peer(ctx.report.rows, sz, args.e2e_method)
    ctx.report.meta["wall_s"] = time.perf_counter() - ctx.budget.t0
    text = summary_text(ctx.report)
    print("\n" + text, flush=True)
    json_path = ctx.report.save()  # (also the provisional table, replaced next)
    with open(os.path.join(args.out, "bench.md"), "w") as f:
        f.write(text + "\n")
    print(f"wrote {json_path} and {os.path.join(args.out, 'bench.md')}", flush=True)
    return 0


# Quick mode compiles a dozen tiny programs: skipping LLVM's expensive passes
# compiles them faster on a CPU (as tests/conftest.py does; the backend reads
# XLA_FLAGS when first used, after the imports above).
QUICK_XLA_FLAGS = "--xla_llvm_disable_expensive_passes=true"

if __name__ == "__main__":
    if "--quick" in sys.argv[1:]:
        os.environ.setdefault("XLA_FLAGS", QUICK_XLA_FLAGS)
    raise SystemExit(main())
