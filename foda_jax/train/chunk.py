"""One iteration (act, store, learn) and the programs made of them.

:func:`update` is one iteration of jittable envs; :func:`make_chunk` scans it;
:func:`make_train` is a whole run as one scan; :func:`make_update` is the
notebook's (init, update) pair. :func:`act_step` and :func:`host_step` are
an iteration's two halves for envs stepped outside the program (the host loop).
"""
from __future__ import annotations

from typing import Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp

from foda_jax import replay
from foda_jax.agent import Agent, build, compiler_options
from foda_jax.config import Config
from foda_jax.envs import wrapper
from foda_jax.envs.wrapper import Transition
from foda_jax.experimental.foda_lr import maybe_refresh
from foda_jax.layout import Layout
from foda_jax.train.learning import learn_many
from foda_jax.train.phases import check_phase, iters_total, warming_up
from foda_jax.train.state import TrainState, init_state

Array = jax.Array


def act(agent: Agent, actor_params, obs: Array, key: Array, explore: Array) -> Array:
    """Actions [E, act] for obs [E, obs]: uniform if ``explore``, else pi's sample."""
    k1, k2 = jax.random.split(key)
    a, _ = agent.losses.policy(actor_params, obs, k1)
    rand = jax.random.uniform(k2, a.shape, jnp.float32, -1.0, 1.0)
    return jnp.where(explore, rand, a)


def insert(agent: Agent, buffer: replay.ReplayState, trans: Transition) -> replay.ReplayState:
    """Add one batch of transitions; record finished episodes if ReMERT needs h."""
    buffer = replay.add(buffer, trans, prioritized="per" in agent.cfg.active_learners)
    if "remert" in agent.cfg.active_learners:
        buffer = replay.close_episodes(buffer, trans, agent.spec.episode_length)
    return buffer


def act_step(agent: Agent, state: TrainState, obs: Array) -> Tuple[TrainState, Array]:
    """Split the run's key and pick actions [E, act] for obs [E, obs] as :func:`update` does
    (the host loop's acting half of an iteration, for envs stepped outside the program)."""
    key, k_act = jax.random.split(state.key)
    explore = warming_up(agent.cfg, state.step)
    return state.replace(key=key), act(agent, state.actor.params, obs, k_act, explore)


def host_step(agent: Agent, state: TrainState, trans: Transition, running_t: Array, next_obs: Array,
              run_axis: Optional[str] = None):
    """One iteration of a host-stepped env: insert ``trans`` [E], refresh if due
    (:func:`maybe_refresh`), learn, count the step, act on
    ``next_obs`` [E, obs]. Returns (state, next actions [E, act], learn metrics).

    With :func:`act_step` before the first call, the key splits and step
    counts are those of :func:`update`. ``run_axis`` as in :func:`update`.
    """
    state = state.replace(replay=insert(agent, state.replay, trans))
    state = maybe_refresh(agent, state, run_axis)
    state, m = learn_many(agent, state, running_t, run_axis)
    state = state.replace(step=state.step + 1)
    state, actions = act_step(agent, state, next_obs)
    return state, actions, m


def update(agent: Agent, state: TrainState, run_axis: Optional[str] = None,
           phase: str = "any") -> Tuple[TrainState, Dict[str, Array]]:
    """One iteration: every env takes one step, the batch is stored, foda-lr's
    buffer refresh runs if due (:func:`maybe_refresh`), then learn.

    ``run_axis``: the ``axis_name`` of an enclosing ``jax.vmap`` over runs,
    if any; the env resets are then computed only on steps where some episode
    of some run ended (see :func:`foda_jax.envs.wrapper.batch_step`). The
    result is the same either way. ``phase``: see :func:`make_chunk`.
    """
    cfg = agent.cfg
    check_phase(phase)
    key, k_act = jax.random.split(state.key)
    explore = {"warmup": True, "learning": False}.get(phase, warming_up(cfg, state.step))
    actions = act(agent, state.actor.params, state.env.obs, k_act, explore)
    env, trans = wrapper.batch_step(agent.spec, state.env, actions, run_axis)
    state = state.replace(env=env, key=key, replay=insert(agent, state.replay, trans))
    state = maybe_refresh(agent, state, run_axis, phase)
    state, m = learn_many(agent, state, env.t, run_axis, phase)
    done = (trans.terminated | trans.truncated).astype(jnp.float32)
    m.update(reward=jnp.mean(trans.reward), episodes_done=jnp.sum(done),
             return_sum=jnp.sum(done * trans.ret))
    return state.replace(step=state.step + 1), m


def make_update(cfg: Config, agent: Optional[Agent] = None, layout: Optional[Layout] = None):
    """Notebook API: (init, update) for ``cfg``, both jitted (``agent``: built from ``cfg`` and
    ``layout`` if not given; :func:`foda_jax.agent.build`).

    ``init(key, hyper) -> TrainState``; ``update(state) -> (state, metrics)``; both compile
    with the agent's XLA options (``agent.layout.concurrent_kernels``: :func:`foda_jax.agent.compiler_options`).
    """
    agent = agent if agent is not None else build(cfg, layout=layout)
    options = compiler_options(agent.layout)
    return (jax.jit(lambda k, h: init_state(agent, k, h), compiler_options=options),
            jax.jit(lambda s: update(agent, s), compiler_options=options))


RUN_AXIS = "run"  # axis_name of the runner's vmap over runs


def make_chunk(agent: Agent, length: int, run_axis: Optional[str] = None, phase: str = "any") -> Callable:
    """``chunk(state) -> (state, metrics[length])``: ``length`` updates in one scan.

    Vmap it with ``axis_name=run_axis`` when ``run_axis`` is given (the
    runner's programs do, with :data:`RUN_AXIS`). ``phase`` (one of
    :data:`foda_jax.train.phases.PHASES`):
    "any" tests at every iteration whether warm-up is over; "warmup" and
    "learning" compile that test away (no branch, no predicate read back to
    the host on a GPU), for a chunk whose every iteration is known to be
    before / after ``cfg.warmup_steps`` (:func:`foda_jax.train.phases.chunk_phase` says which).
    The result is the same as "any"'s on such a chunk (to float rounding:
    XLA fuses the program differently). :func:`foda_jax.runner.loop.run_phase`
    says which the scan loop runs.
    """
    check_phase(phase)

    def chunk(state):
        return jax.lax.scan(lambda s, _: update(agent, s, run_axis, phase), state, None, length=length)
    return chunk


def make_train(cfg: Config, agent: Optional[Agent] = None, run_axis: Optional[str] = None,
               layout: Optional[Layout] = None) -> Callable:
    """``train(key, hyper) -> (final TrainState, per-iteration metrics)``: pure, jittable.

    Runs ``total_steps // num_envs`` iterations in a single ``lax.scan``.
    For many runs, ``jax.vmap(make_train(cfg, run_axis=RUN_AXIS),
    axis_name=RUN_AXIS)(keys, hypers)`` keeps env resets and the warm-up test
    real branches (a plain ``jax.vmap(make_train(cfg))`` gives the same
    result but computes a reset every step, which is slow for Playground's
    DM Control tasks). ``agent``: built from ``cfg`` and ``layout`` if not given.
    """
    agent = agent if agent is not None else build(cfg, layout=layout)
    iters = iters_total(cfg)

    def train(key, hyper):
        return make_chunk(agent, iters, run_axis)(init_state(agent, key, hyper))
    return train
