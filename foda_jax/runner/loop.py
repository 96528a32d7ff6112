"""The scan loop: chunks of the jitted program, progress, evaluation, logging, checkpoints.

One program runs R runs at once (seeds x methods x swept scalars): the
TrainState has a leading run axis made by ``jax.vmap``. :func:`run` calls
the jitted chunk (``chunk_steps`` env steps per run), reads back
chunk-averaged metrics, evaluates, writes ``metrics.csv`` (long format, one
row per run and chunk), TensorBoard events per run (and W&B scalars with a
tracker), exports every run's policy at each evaluation. A run whose losses
went non-finite is frozen by the program and named once (:mod:`foda_jax.runner.diverge`);
the loop stops with a clear message when every run has (or, with
``stop_on_diverge``, at the first).
"""
from __future__ import annotations

import os
import time
from typing import Dict, List, Optional, Tuple

import jax
import numpy as np

from foda_jax import train
from foda_jax.agent import Agent, build
from foda_jax.config import Config
from foda_jax.runner import diverge, logs, sharding
from foda_jax.runner.logs import Logger, NonFiniteError, SteadyRate
from foda_jax.runner.memory import check_memory
from foda_jax.runner.options import RunOptions
from foda_jax.runner.policy_export import Exporter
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
    """Compile the first chunk's program here, then the other chunks' and the evaluation's in
    background threads while the first chunk runs (:meth:`Programs.precompile`)."""
    if not chunks:
        return
    progs.precompile(state, chunks[:1], eval_keys, evaluate=False)
    progs.chunk_of(*chunks[0])  # waits for its compile
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 0))(eval_keys)  # the shape evaluate is called with
    progs.precompile(state, chunks[1:], keys)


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
    """Train every run of ``run_spec`` to cfg.total_steps env steps per run, driven as ``options``
    (:class:`foda_jax.runner.options.RunOptions`) says.

    Chunks end on multiples of ``options.chunk_steps`` (and at the end), so a
    resumed run cuts its chunks where an uninterrupted one does. ``ckpt``
    (a :class:`foda_jax.runner.checkpoint.Manager` or None) saves at its
    interval and at the end; ``state`` resumes from a restored run-stacked
    TrainState. Returns a summary dict (final eval returns, wall time,
    env-steps/s, ``diverged_at``, the final state). A run that goes non-finite
    is frozen and goes on frozen (:mod:`foda_jax.runner.diverge`); raises
    NonFiniteError (after writing the chunk's rows, without saving) once every
    run has diverged, or at the first if ``options.stop_on_diverge``. ``options.devices``
    (None = all, or an int): the run axis is sharded over them (ValueError if they do not
    divide R). ``agent``: the built agent of ``cfg`` (its env built once by
    the caller, which has checked the replay memory); None builds it here
    and, for a fresh run, checks the memory (ConfigError if it cannot fit).
    ``options.keep_policies``: policy exports kept per run besides its best (0:
    none; :mod:`foda_jax.runner.policy_export`); ``tracker``: a
    :class:`foda_jax.runner.tracking.WandbTracker` (closed at the end) or None.
    ``stop`` (a :class:`foda_jax.runner.preempt.StopOnSignal` or None) is
    checked before every chunk: after SIGTERM/SIGINT the loop saves and
    raises :class:`foda_jax.runner.preempt.Stopped`. ``options.precompile``: the
    first chunk's program compiles before the loop, then the other
    full-length chunk programs and the evaluation compile in background
    threads while it runs (:meth:`Programs.precompile`); the training is
    the same.
    """
    cfg = run_spec.cfg
    mesh = sharding.run_mesh(sharding.resolve_devices(options.devices, run_spec.num_runs))
    fresh = agent is None
    agent = build(cfg) if fresh else agent
    groups = groups_of(agent.layout, run_spec.labels) if mesh.devices.size == 1 else None
    if fresh and state is None:
        check_memory(cfg, run_spec.num_runs // mesh.devices.size, agent.spec, grouped=groups is not None)
    progs = Programs(agent, logs.chunk_iters(cfg, options.chunk_steps), options.eval_episodes, mesh, groups)
    os.makedirs(run_dir, exist_ok=True)
    total = logs.iters_total(cfg)
    resumed = state is not None
    state = state if resumed else progs.init(run_spec.keys, run_spec.hypers)
    logger = Logger(run_dir, run_spec.labels, append=resumed, cfg=cfg, tracker=tracker, say=log)
    it = int(np.asarray(state.step).reshape(-1)[0])
    loop = _Loop(run_spec, progs, options, it, log, Exporter(run_dir, cfg, run_spec.labels, options.keep_policies))
    loop.watch = diverge.Watch(run_spec.labels, state, options.stop_on_diverge, lambda line: loop.log(line))
    _notes(cfg, it, total, progs.chunk_iters, log)
    if options.precompile:
        _precompile(progs, state, planned_chunks(cfg, it, total, progs.chunk_iters), loop.eval_keys)
    bar = logs.progress_bar(options.progress, total * cfg.num_envs, it * cfg.num_envs, run_spec.num_runs)
    if bar is not None and log is print:
        loop.log = bar.write
    try:
        while loop.it < total:
            if stop is not None:
                stop.check(ckpt, loop.it * cfg.num_envs, state)
            state = loop.step(state, total, logger, ckpt)
            logs.advance(bar, loop.last_n * cfg.num_envs, loop.rate())
    finally:
        logger.close()
        if bar is not None:
            bar.close()
    return loop.finish(run_dir, state)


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


class _Loop:
    """The scan loop's bookkeeping: one call of :meth:`step` per chunk."""

    def __init__(self, run_spec: RunSpec, progs: Programs, options: RunOptions, it: int, log, export):
        self.run_spec, self.progs, self.options, self.log = run_spec, progs, options, log
        self.eval_every = options.eval_every
        self.export = export
        self.cfg = run_spec.cfg
        self.it = self.it0 = it
        # each run's eval episodes derive from its own key and the step only
        self.eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 12345))(run_spec.keys)
        self.curve, self.evals, self.t0, self.last_n = logs.GroupCurve(run_spec.labels), None, time.time(), 0
        self.poison_runs = diverge.poison_runs(options, run_spec.num_runs)  # the NaN test hook's runs
        self.poisoned = False
        self.watch: Optional[diverge.Watch] = None  # set by run(), from the state it starts from
        self.steady = SteadyRate()

    def step(self, state, iters_total: int, logger: "Logger", ckpt):
        """Run one chunk to the next boundary; stop on non-finite, eval, log, checkpoint."""
        cfg, c = self.cfg, self.progs.chunk_iters
        n = logs.chunk_length(self.it, c, iters_total)
        state = self._maybe_poison(state)
        prev = self.it * cfg.num_envs
        t0 = time.time()
        phase = run_phase(cfg, self.it, n, c)
        state, metrics = self.progs.chunk_of(n, phase)(state)
        self.it, self.last_n = self.it + n, n
        env_steps = self.it * cfg.num_envs
        summary = logs.chunk_summary(metrics)  # blocks until the chunk is done
        t1 = time.time()
        try:
            at = self.watch.check(state, self.it - n, cfg.num_envs, metrics, lambda: diverge.last_good(ckpt))
        except NonFiniteError:
            logger.write(env_steps, summary, None, self.watch.known)  # the chunk's rows, for diagnosis
            raise
        final = self.it >= iters_total
        self.evals = self._evaluate(state, env_steps) if final or logs.eval_due(prev, env_steps, self.eval_every) else None
        t2 = time.time()
        logger.write(env_steps, summary, self.evals, at)
        steps = n * cfg.num_envs * self.run_spec.num_runs
        save_s = logger.save_and_time(ckpt, env_steps, state, final, steps, t1 - t0, t2 - t1)
        self.steady.add((n, phase), steps, t1 - t0, t2 - t1, save_s, evaluated=self.evals is not None)
        return state

    def _maybe_poison(self, state):
        """The debug_nan_at_step test hook: NaN every stored reward of the hook's runs
        (``debug_nan_runs``, default all) once the step is reached."""
        k = self.options.debug_nan_at_step
        if self.poison_runs is None or self.poisoned or self.it * self.cfg.num_envs < k:
            return state
        self.poisoned = True
        return diverge.poison(state, self.poison_runs)

    def _evaluate(self, state, env_steps: int) -> np.ndarray:
        keys = jax.vmap(lambda k: jax.random.fold_in(k, self.it))(self.eval_keys)
        evals = np.asarray(self.progs.evaluate(state.actor.params, keys))
        self.curve.add(env_steps, evals)
        self.log(logs.eval_line(env_steps, self.run_spec.labels, evals))
        self.export(env_steps, state.actor.params, evals)
        return evals

    def rate(self) -> float:
        """Env steps per second over all runs, of chunks that did not compile (evals, saves included)."""
        return self.steady.rate() or 0.0

    def finish(self, run_dir: str, state) -> Dict[str, object]:
        """Print the curve, write summary.json, return the summary dict.

        ``env_steps_per_s`` is over the whole wall time (compiles included);
        ``steady_env_steps_per_s`` (None if every chunk compiled its program)
        counts only chunks whose program had already run, plus the
        evaluations and saves after the first evaluation: it leaves out every
        compile (first chunk, a shorter last chunk, first evaluation).
        """
        wall = time.time() - self.t0
        if self.curve.xs:
            self.log(self.curve.text())
        steps = (self.it - self.it0) * self.cfg.num_envs * self.run_spec.num_runs
        summary = logs.write_summary(run_dir, self.run_spec.labels, self.evals, wall, steps, self.steady.rate(),
                                     self.watch.known)
        return {"state": state, **summary}
