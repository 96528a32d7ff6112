"""The scan loop: the jitted chunk programs as the source of :mod:`foda_jax.runner.driver`.

One program runs R runs at once (seeds x methods x swept scalars): the
TrainState has a leading run axis made by ``jax.vmap``. :class:`ScanSource`
gives the driver the jitted chunk (``chunk_steps`` env steps per run) in the
phase its iterations need (:func:`run_phase`), its chunk-averaged metrics and
the jitted evaluation; the driver evaluates, logs, exports, checkpoints and
watches for diverged runs (frozen by the program and named once,
:mod:`foda_jax.runner.diverge`). :func:`run` is the two together.
"""
from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import jax
import numpy as np

from foda_jax import train
from foda_jax.agent import Agent, build
from foda_jax.config import Config
from foda_jax.runner import driver, sharding
from foda_jax.runner.report import logs
from foda_jax.runner.memory import check_memory
from foda_jax.runner.options import RunOptions
from foda_jax.runner.groups import groups_of
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import RunSpec


def warmup_ends_inside_a_chunk(cfg: Config, chunk_iters: int) -> bool:
    """Whether the first learning iteration falls strictly inside a chunk (chunks end on
    multiples of ``chunk_iters``): then the loop keeps the chunk with the warm-up test."""
    return train.first_learning_iter(cfg) % chunk_iters != 0


def run_phase(cfg: Config, it: int, n: int, chunk_iters: int) -> str:
    """The :data:`train.PHASES` entry the loop compiles iterations ``[it, it + n)`` in.

    "warmup" while the chunk is all warm-up; after it "learning" (no warm-up
    test) if warm-up ends at a chunk boundary, else "any" from the chunk it
    ends in on: one learning program per chunk length, never two.
    """
    phase = train.chunk_phase(cfg, it, n)
    if phase == "learning" and warmup_ends_inside_a_chunk(cfg, chunk_iters):
        return "any"
    return phase


def _precompile(progs: Programs, state, chunks, eval_keys) -> None:
    """Start compiling every chunk program of ``chunks`` and the evaluation at once, in background
    threads (:meth:`Programs.precompile`), from the shapes of ``state`` (arrays or
    ShapeDtypeStructs): the first chunk runs as soon as its own program is ready."""
    if not chunks:
        return
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(eval_keys)  # the shape evaluate is called with
    progs.precompile(state, chunks, keys)


def planned_chunks(cfg: Config, it: int, total: int, chunk_iters: int) -> List[Tuple[int, str]]:
    """The distinct (iterations, phase) chunk programs iterations ``[it, total)`` run, in order of
    first use: the first chunk's and every full-length chunk's (a shorter last chunk is left
    to compile when it comes, as a run stopped early never needs it)."""
    out: List[Tuple[int, str]] = []
    while it < total:
        n = logs.chunk_length(it, chunk_iters, total)
        key = (n, run_phase(cfg, it, n, chunk_iters))
        if key in out and key[1] != "warmup":
            break  # past warm-up every full chunk runs this program
        if key not in out and (not out or n == chunk_iters):
            out.append(key)
        it += n
    return out


def run(run_spec: RunSpec, run_dir: str, options: RunOptions = RunOptions(), ckpt=None, state=None,
        log=print, agent: Optional[Agent] = None, tracker=None, stop=None) -> Dict[str, object]:
    """Train every run of ``run_spec`` to cfg.total_steps env steps per run in jitted chunks of
    ``options.chunk_steps`` env steps, driven as ``options`` says: :func:`foda_jax.runner.driver.run`
    with a :class:`ScanSource` (``ckpt``, ``state``, ``log``, ``tracker`` and ``stop`` as there).

    ``options.devices`` (None = all, or an int): the run axis is sharded over them (ValueError
    if they do not divide R). ``agent``: the built agent of ``cfg`` (its env built once by the
    caller, which has checked the replay memory); None builds it here and, for a fresh run,
    checks the memory (ConfigError if it cannot fit). ``options.precompile``: every full-length
    chunk program and the evaluation compile in background threads from the start, beside the
    init program (:meth:`ScanSource.init`, :meth:`Programs.precompile`); the training is the same.
    """
    source = ScanSource(run_spec, options, agent, check_memory_first=agent is None and state is None)
    return driver.run(run_spec, run_dir, source, options, ckpt=ckpt, state=state, log=log, tracker=tracker,
                      stop=stop)


def _notes(cfg: Config, it: int, total: int, chunk: int, log) -> None:
    """Say when the run compiles more programs than it needs (a short last chunk, a warm-up test)."""
    tail = total % chunk
    if tail and total > chunk:
        log(f"note: the last chunk is {tail * cfg.num_envs} env steps, shorter than the others "
            f"({chunk * cfg.num_envs}), and compiles its own program; a --chunk-steps whose "
            f"iterations divide the run's {total} avoids that")
    if it < train.first_learning_iter(cfg) < total and warmup_ends_inside_a_chunk(cfg, chunk):
        log(f"note: warm-up ({cfg.warmup_steps} env steps) ends inside a chunk, so every learning chunk "
            f"tests for it (slower, docs/performance.md); a --warmup that is a multiple "
            f"of --chunk-steps ({chunk * cfg.num_envs}) avoids that")


class ScanSource:
    """The scan loop's chunks for :func:`foda_jax.runner.driver.run`: the jitted, run-vmapped chunk
    programs of :class:`Programs` (on one device or split over a mesh, in run groups on one)."""

    def __init__(self, run_spec: RunSpec, options: RunOptions, agent: Optional[Agent] = None,
                 check_memory_first: bool = False):
        cfg = run_spec.cfg
        self.run_spec, self.options, self.cfg = run_spec, options, cfg
        mesh = sharding.run_mesh(sharding.resolve_devices(options.devices, run_spec.num_runs))
        agent = build(cfg) if agent is None else agent
        groups = groups_of(agent.layout, run_spec.labels) if mesh.devices.size == 1 else None
        if check_memory_first:
            check_memory(cfg, run_spec.num_runs // mesh.devices.size, agent.spec, grouped=groups is not None)
        self.progs = Programs(agent, logs.chunk_iters(cfg, options.chunk_steps), options.eval_episodes, mesh, groups)
        self.chunk_iters = self.progs.chunk_iters
        # each run's eval episodes derive from its own key and the step only
        self.eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 12345))(run_spec.keys)
        self._compiling = False  # whether the compiles ahead have started

    def init(self, state):
        """``state`` (a restored one), else the fresh states of the runs' keys and Hyper points.

        With ``options.precompile`` a fresh run's chunk programs and evaluation start compiling
        from the states' shapes (``jax.eval_shape``) before the init program compiles and runs,
        so that all of them compile at once (docs/performance.md, "Compile")."""
        if state is not None:
            return state
        keys, hypers = self.run_spec.keys, self.run_spec.hypers
        if self.options.precompile:
            self._compile_ahead(jax.eval_shape(self.progs.init, keys, hypers), 0)
        return self.progs.init(keys, hypers)

    def prepare(self, state, it: int, total: int, log) -> None:
        """The notes on extra programs, and with ``options.precompile`` the compiles ahead (a
        resumed run's; a fresh run's started in :meth:`init`)."""
        _notes(self.cfg, it, total, self.chunk_iters, log)
        if self.options.precompile and not self._compiling:
            self._compile_ahead(state, it)

    def _compile_ahead(self, state, it: int) -> None:
        """Start compiling the programs iterations ``[it, total)`` run, from ``state``'s shapes."""
        self._compiling = True
        total = logs.iters_total(self.cfg)
        _precompile(self.progs, state, planned_chunks(self.cfg, it, total, self.chunk_iters), self.eval_keys)

    def chunk(self, state, it: int, n: int):
        """The chunk program of ``n`` iterations in its phase; (state, summary, metrics, (n, phase))."""
        phase = run_phase(self.cfg, it, n, self.chunk_iters)
        state, metrics = self.progs.chunk_of(n, phase)(state)
        return state, logs.chunk_summary(metrics), metrics, (n, phase)  # the summary blocks until it is done

    def evaluate(self, state, it: int, env_steps: int):
        """The jitted evaluation of every run's actor, keys from the run's eval key and ``it``."""
        keys = jax.vmap(lambda k: jax.random.fold_in(k, it))(self.eval_keys)
        return np.asarray(self.progs.evaluate(state.actor.params, keys)), {}

    def close(self) -> None:
        """Nothing to release (the programs go with the object)."""
