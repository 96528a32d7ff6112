"""The jitted, run-vmapped programs of one Agent, on one device or split over a device mesh.

Every program takes and returns run-stacked trees (leading axis R). With a
``mesh`` (:func:`foda_jax.runner.sharding.run_mesh`) each device runs its own
R/D runs inside a ``shard_map`` (no cross-device collective), and host or
other-device arrays passed in are placed on the mesh first; without one
every program is a plain ``jax.jit``.
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Dict, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, PartitionSpec

from foda_jax import train
from foda_jax.agent import Agent, compiler_options
from foda_jax.runner import groups as run_groups
from foda_jax.runner import sharding


def over_runs(batched: Callable, single: Callable) -> Callable:
    """``fn(tree [R, ...])``: ``batched`` (the run-vmapped program) when R > 1, ``single`` (the
    same program of one run, no vmap) on the squeezed tree when R == 1 (R is static when traced).

    The results are the same; a vmap over one run costs time on a CPU (its batched dots and
    slices: about 7 % of SAC's one-run chunk on the 2-core CPU, docs/performance.md).
    """
    def fn(tree):
        if jax.tree_util.tree_leaves(tree)[0].shape[0] != 1:
            return batched(tree)
        out = single(jax.tree_util.tree_map(lambda x: x[0], tree))
        return jax.tree_util.tree_map(lambda x: x[None], out)
    return fn


class Programs:
    """The programs of ``agent``, each compiled on first use (or ahead: :meth:`precompile`).

    Scan loop (envs inside the program): ``init(keys, hypers)``,
    ``chunk_of(n, phase)(state)`` (``n`` iterations in a :data:`train.PHASES`
    entry), ``chunk`` (= ``chunk_of(chunk_iters)``), ``evaluate(params, keys)``.
    Host loop (envs stepped outside): ``host_init``, ``act``, ``step``,
    ``mean_action`` (see :func:`train.act_step`, :func:`train.host_step`).

    ``groups`` (:func:`foda_jax.runner.groups.run_groups`; on one device only):
    the scan loop's chunks step each group of runs with its own learners
    (:func:`foda_jax.runner.groups.grouped_chunk`); None: one vmap over all runs.
    """

    def __init__(self, agent: Agent, chunk_iters: int = 1, eval_episodes: int = 1,
                 mesh: Optional[Mesh] = None, groups: Optional[run_groups.Groups] = None):
        if groups is not None and mesh is not None and mesh.devices.size > 1:
            raise ValueError("run groups need one device (no mesh over several)")
        self.agent, self.chunk_iters, self.eval_episodes, self.mesh = agent, chunk_iters, eval_episodes, mesh
        self.groups = groups
        self._group_agents = None if groups is None else run_groups.group_agents(agent, groups)
        self.num_devices = 1 if mesh is None else mesh.devices.size
        self._chunks, self._cache = {}, {}
        self._pending: Dict[object, Future] = {}  # programs compiling in the background (precompile)

    def _jit(self, fn: Callable, donate: bool = False, local: bool = False):
        """``jax.jit`` of run-vmapped ``fn`` (first argument donated if ``donate``) with the agent's
        XLA options (:func:`foda_jax.agent.compiler_options`); on a mesh split over the run axis,
        inside a ``shard_map`` when ``local`` (per-device run vmap)."""
        donate_argnums = 0 if donate else ()
        options = compiler_options(self.agent.layout)
        if self.mesh is None:
            return jax.jit(fn, donate_argnums=donate_argnums, compiler_options=options)
        if local:
            runs = PartitionSpec(sharding.AXIS)  # a prefix of every argument and of the output
            fn = jax.shard_map(fn, mesh=self.mesh, in_specs=runs, out_specs=runs, check_vma=False)
        return sharding.sharded_jit(fn, self.mesh, donate_argnums=donate_argnums, compiler_options=options)

    def _once(self, name: str, make: Callable):
        if name not in self._cache:
            self._cache[name] = make()
        return self._cache[name]

    # --- the scan loop ---------------------------------------------------------
    @property
    def init(self):
        """``init(keys [R], hypers) -> TrainState`` [R]: fresh states with reset envs."""
        agent = self.agent
        return self._once("init", lambda: self._jit(jax.vmap(lambda k, h: train.init_state(agent, k, h))))

    @property
    def chunk(self):
        """The full chunk: ``chunk_of(chunk_iters)``."""
        return self.chunk_of(self.chunk_iters)

    def chunk_of(self, n: int, phase: str = "any"):
        """``chunk(state) -> (state, metrics [R, n])``: ``n`` iterations in ``phase``
        (:func:`train.make_chunk`); the state is donated. Waits for its background compile, if any."""
        self._wait((n, phase))
        return self._chunk_jit(n, phase)

    def _chunk_jit(self, n: int, phase: str):
        if (n, phase) not in self._chunks and self.groups is not None:
            fn = run_groups.grouped_chunk(self._group_agents, self.groups, n, phase)
            self._chunks[n, phase] = self._jit(fn, donate=True, local=True)
        if (n, phase) not in self._chunks:
            # each device vmaps over its own runs, so the "did any episode end" reduction over
            # train.RUN_AXIS stays on the device: resets are computed only when a local run needs one
            fn = over_runs(jax.vmap(train.make_chunk(self.agent, n, train.RUN_AXIS, phase), axis_name=train.RUN_AXIS),
                           train.make_chunk(self.agent, n, None, phase))
            self._chunks[n, phase] = self._jit(fn, donate=True, local=True)
        return self._chunks[n, phase]

    @property
    def evaluate(self):
        """``evaluate(actor_params [R], keys [R]) -> mean eval return [R]`` (:func:`train.make_eval`)."""
        self._wait("evaluate")
        return self._evaluate_jit()

    def _evaluate_jit(self):
        return self._once("evaluate", lambda: self._jit(jax.vmap(train.make_eval(self.agent, self.eval_episodes))))

    # --- compiling ahead -------------------------------------------------------
    def precompile(self, state, chunks: Sequence[Tuple[int, str]], eval_keys, evaluate: bool = True) -> None:
        """Start compiling the chunk programs ``chunks`` ([(n, phase), ...]) and (if ``evaluate``)
        ``evaluate``, one background thread each, from the shapes of ``state`` (run-stacked) and
        ``eval_keys`` [R].

        :meth:`chunk_of` and :attr:`evaluate` wait for their own program only, so the first
        chunk runs while the others still compile; XLA compiles outside Python's lock, so the
        compiles overlap each other and the running chunk. The executables land in JAX's
        compilation cache, so the calls that follow compile nothing (tests/test_train.py). A
        compile error is raised by the call that waits for it.
        """
        specs = _abstract(state)
        jobs = {key: (lambda k=key: self._chunk_jit(*k).lower(specs).compile()) for key in chunks}
        if evaluate:
            params, keys = _abstract(state.actor.params), _abstract(eval_keys)
            jobs["evaluate"] = lambda: self._evaluate_jit().lower(params, keys).compile()
        jobs = {k: job for k, job in jobs.items() if k not in self._pending}
        if not jobs:
            return
        pool = ThreadPoolExecutor(max_workers=len(jobs), thread_name_prefix="precompile")
        self._pending.update({k: pool.submit(job) for k, job in jobs.items()})
        pool.shutdown(wait=False)

    def _wait(self, key) -> None:
        """Block until ``key``'s background compile is done (re-raising its error); no-op if none."""
        fut = self._pending.pop(key, None)
        if fut is not None:
            fut.result()

    # --- the host loop ---------------------------------------------------------
    @property
    def host_init(self):
        """``host_init(keys, hypers) -> TrainState`` [R] without env states (host envs hold them)."""
        agent = self.agent

        def make():
            # lax.map, not vmap: the same states, but XLA compiles flax's initialisers for one run
            one = lambda kh: train.init_state(agent, *kh).replace(env=None)  # noqa: E731
            return self._jit(lambda keys, hypers: jax.lax.map(one, (keys, hypers)), local=True)
        return self._once("host_init", make)

    @property
    def act(self):
        """``act(state, obs [R, E, obs]) -> (state, actions)``: :func:`train.act_step` per run."""
        agent = self.agent
        return self._once("act", lambda: self._jit(jax.vmap(lambda s, o: train.act_step(agent, s, o)),
                                                   donate=True, local=True))

    @property
    def step(self):
        """``step(state, trans, running_t, next_obs) -> (state, actions, metrics)``:
        :func:`train.host_step` per run."""
        agent = self.agent
        fn = jax.vmap(lambda s, tr, rt, o: train.host_step(agent, s, tr, rt, o, train.RUN_AXIS),
                      axis_name=train.RUN_AXIS)
        return self._once("step", lambda: self._jit(fn, donate=True, local=True))

    @property
    def mean_action(self):
        """``mean_action(actor_params, obs [R, E, obs]) -> tanh(mu)``: the deterministic policy."""
        agent = self.agent
        fn = jax.vmap(lambda p, o: jnp.tanh(agent.actor.apply(p, o)[0]))
        return self._once("mean_action", lambda: self._jit(fn, local=True))


def _abstract(tree):
    """``tree``'s arrays as ShapeDtypeStructs with their shardings and weak types (what a jit call keys on)."""
    def one(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            return x
        if isinstance(x, jax.Array):
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding, weak_type=x.aval.weak_type)
        x = jnp.asarray(x)
        return jax.ShapeDtypeStruct(x.shape, x.dtype)
    return jax.tree_util.tree_map(one, tree)
