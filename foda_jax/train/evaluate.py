"""The in-program evaluation of a policy's mean action (:func:`make_eval`)."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from foda_jax.agent import Agent
from foda_jax.envs import wrapper


def make_eval(agent: Agent, episodes: int) -> Callable:
    """``evaluate(actor_params, key) -> mean return`` of the mean action (tanh(mu)).

    Runs ``episodes`` envs in parallel for one full episode each; returns are
    counted up to each env's first termination or truncation. Envs are not
    reset (an ended env keeps stepping, its rewards masked out).
    """
    spec = agent.spec

    def evaluate(actor_params, key):
        env = wrapper.batch_reset(spec, key, episodes)

        def body(carry, _):
            env, alive, total = carry
            mean, _ = agent.actor.apply(actor_params, env.obs)
            env, tr = wrapper.batch_advance(spec, env, jnp.tanh(mean))
            total = total + jnp.where(alive > 0, tr.reward, 0.0)
            alive = alive * (1.0 - (tr.terminated | tr.truncated).astype(jnp.float32))
            return (env, alive, total), None

        init = (env, jnp.ones((episodes,)), jnp.zeros((episodes,)))
        (_, _, total), _ = jax.lax.scan(body, init, None, length=spec.episode_length)
        return jnp.mean(total)
    return evaluate
