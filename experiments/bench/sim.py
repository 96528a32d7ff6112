"""The ``sim`` and ``host`` sections: the simulators alone (JAX's, in a scan; MetaWorld's on the host)."""
from __future__ import annotations

import os
import statistics
from typing import Any, Callable, Dict

import jax
import jax.numpy as jnp

from experiments.bench.sizes import Sizes
from experiments.bench.timing import measure, rate_row
from foda_jax.envs import wrapper
from foda_jax.envs.base import EnvSpec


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
