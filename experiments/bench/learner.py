"""The ``updates`` and ``seeds`` sections: the jitted learning step alone over a pre-filled buffer."""
from __future__ import annotations

from typing import Any, Callable, Dict, Optional

import jax
import jax.numpy as jnp

from experiments.bench.sizes import SYNTH_ACT, SYNTH_EPISODE, SYNTH_OBS, Sizes, dims
from experiments.bench.timing import eager, measure, rate_row, stack_runs
from foda_jax import layout as layouts
from foda_jax import replay, train
from foda_jax.agent import Agent, build, compiler_options
from foda_jax.config import Config, hyper_for
from foda_jax.envs.base import EnvSpec
from foda_jax.layout import Layout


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
    settings = dict(method=method, hidden=dims(hidden), batch=sz.batch, buffer=buffer,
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
    return f"{method} {dims(hidden)}" + ("" if seeds is None else f" x{seeds} seeds") + (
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
