"""The one driver of a run: every host concern of the training loop, once.

A run's chunks come from a *source*: the scan loop's jitted chunk programs
(:class:`foda_jax.runner.loop.ScanSource`) or the host loop's host-stepped
envs feeding the jitted learning step (:class:`foda_jax.runner.host_loop.HostSource`).
:func:`run` drives either the same way: the progress bar, the logs
(``metrics.csv``, ``timing.csv``, TensorBoard, W&B; :class:`foda_jax.runner.report.logs.Logger`),
the policy exports, the console's text curve, the steady rate, the diverged
runs' watch (:mod:`foda_jax.runner.diverge`), the evaluation schedule, the
checkpoint saves, ``summary.json``, the stop signals' check and the NaN test
hook. A source has

* ``init(state) -> state``: the state the run starts from (``state``, a
  restored one, or None for a fresh one);
* ``prepare(state, it, total, log)``: anything before the first chunk (the
  scan's notes and ahead-of-time compiles);
* ``chunk_iters``: iterations of a full chunk (chunks end on its multiples
  and at the end, so a resumed run cuts them where an uninterrupted one does);
* ``chunk(state, it, n) -> (state, summary, metrics, program)``: ``n``
  iterations from ``it``; ``summary`` the chunk's per-run means [R] (with the
  evaluation's extra columns at their not-evaluated value), ``metrics`` its
  per-iteration metrics that name a diverged run's losses (or None),
  ``program`` what the steady rate counts as one compiled program;
* ``evaluate(state, it, env_steps) -> (returns [R], extra)``: an evaluation,
  ``extra`` its further columns (name -> [R]), each logged and printed;
* ``close()``: release what it holds (called once, whatever happened).
"""
from __future__ import annotations

import os
import time
from typing import Dict

import numpy as np

from foda_jax.runner import diverge
from foda_jax.runner.report import logs
from foda_jax.runner.report.logs import Logger, NonFiniteError, SteadyRate
from foda_jax.runner.options import RunOptions
from foda_jax.runner.rundir.policy_export import Exporter
from foda_jax.runner.spec import RunSpec


def run(run_spec: RunSpec, run_dir: str, source, options: RunOptions = RunOptions(), ckpt=None, state=None,
        log=print, tracker=None, stop=None) -> Dict[str, object]:
    """Train every run of ``run_spec`` to ``cfg.total_steps`` env steps per run with the chunks of
    ``source`` (see the module doc), driven as ``options`` says; ``source`` is closed at the end.

    ``ckpt`` (a :class:`foda_jax.runner.rundir.checkpoint.Manager` or None) saves at its interval and
    at the end; ``state`` resumes from a restored run-stacked TrainState. A run that goes
    non-finite is frozen and goes on frozen; raises NonFiniteError (after writing the chunk's
    rows, without saving) once every run has diverged, or at the first if
    ``options.stop_on_diverge``. ``tracker``: a :class:`foda_jax.runner.report.tracking.WandbTracker`
    (closed at the end) or None. ``stop`` (a :class:`foda_jax.runner.preempt.StopOnSignal` or
    None) is checked before every chunk: after SIGTERM/SIGINT it saves and raises
    :class:`foda_jax.runner.preempt.Stopped`. Returns a summary dict (final eval returns, wall
    time, env-steps/s, ``diverged_at``, the final state), also written to ``summary.json``.
    """
    try:
        return _Driver(run_spec, run_dir, source, options, log).train(state, ckpt, tracker, stop)
    finally:
        source.close()


class _Driver:
    """One run's host bookkeeping: :meth:`train` calls :meth:`_step` once per chunk."""

    def __init__(self, run_spec: RunSpec, run_dir: str, source, options: RunOptions, log):
        self.run_spec, self.run_dir, self.source, self.options, self.log = run_spec, run_dir, source, options, log
        self.cfg = run_spec.cfg
        self.poison_runs = diverge.poison_runs(options, run_spec.num_runs)  # the NaN test hook's runs, or None
        self.curve, self.evals, self.steady = logs.GroupCurve(run_spec.labels), None, SteadyRate()

    def train(self, state, ckpt, tracker, stop) -> Dict[str, object]:
        """The loop over chunks to the end (or a stop), then :meth:`_finish`."""
        cfg, spec, options = self.cfg, self.run_spec, self.options
        os.makedirs(self.run_dir, exist_ok=True)
        total, resumed = logs.iters_total(cfg), state is not None
        state = self.source.init(state)
        self.it = self.it0 = int(np.asarray(state.step).reshape(-1)[0])
        self.t0 = time.time()
        logger = Logger(self.run_dir, spec.labels, append=resumed, cfg=cfg, tracker=tracker, say=self.log)
        self.export = Exporter(self.run_dir, cfg, spec.labels, options.keep_policies)
        self.watch = diverge.Watch(spec.labels, state, options.stop_on_diverge, lambda line: self.log(line))
        bar = None
        try:
            self.source.prepare(state, self.it, total, self.log)
            bar = logs.progress_bar(options.progress, total * cfg.num_envs, self.it * cfg.num_envs, spec.num_runs)
            if bar is not None and self.log is print:
                self.log = bar.write
            while self.it < total:
                if stop is not None:
                    stop.check(ckpt, self.it * cfg.num_envs, state)
                n = logs.chunk_length(self.it, self.source.chunk_iters, total)
                state = self._step(state, n, total, logger, ckpt)
                logs.advance(bar, n * cfg.num_envs, self.steady.rate() or 0.0)
        finally:
            logger.close()
            if bar is not None:
                bar.close()
        return self._finish(state)

    def _step(self, state, n: int, total: int, logger: Logger, ckpt):
        """One chunk of ``n`` iterations: the NaN hook, the chunk, the diverged runs' check (stop
        if due), the evaluation if due, the chunk's rows, the checkpoint if due, the timing row."""
        num_envs = self.cfg.num_envs
        state = self._maybe_poison(state)
        prev, t0 = self.it * num_envs, time.time()
        state, summary, metrics, program = self.source.chunk(state, self.it, n)  # blocks until it is done
        self.it += n
        env_steps, t1 = self.it * num_envs, time.time()
        try:
            at = self.watch.check(state, self.it - n, num_envs, metrics, lambda: diverge.last_good(ckpt))
        except NonFiniteError:
            logger.write(env_steps, summary, None, self.watch.known)  # the chunk's rows, for diagnosis
            raise
        final = self.it >= total
        due = final or logs.eval_due(prev, env_steps, self.options.eval_every)
        self.evals = self._evaluate(state, env_steps, summary) if due else None
        t2 = time.time()
        logger.write(env_steps, summary, self.evals, at)
        steps = n * num_envs * self.run_spec.num_runs
        save_s = logger.save_and_time(ckpt, env_steps, state, final, steps, t1 - t0, t2 - t1)
        self.steady.add(program, steps, t1 - t0, t2 - t1, save_s, evaluated=self.evals is not None)
        return state

    def _maybe_poison(self, state):
        """The NaN test hook: once the env step reaches ``options.debug_nan_at_step``, NaN every
        stored reward of the hook's runs (``options.debug_nan_runs``, default all)."""
        if self.poison_runs is None or self.it * self.cfg.num_envs < self.options.debug_nan_at_step:
            return state
        state, self.poison_runs = diverge.poison(state, self.poison_runs), None
        return state

    def _evaluate(self, state, env_steps: int, summary: Dict[str, np.ndarray]) -> np.ndarray:
        """Evaluate, add it to the curve, print its lines, export the policies; its extra columns
        go into ``summary``. Returns the eval returns [R]."""
        labels = self.run_spec.labels
        evals, extra = self.source.evaluate(state, self.it, env_steps)
        evals = np.asarray(evals)
        self.curve.add(env_steps, evals)
        self.log(logs.eval_line(env_steps, labels, evals))
        for name, values in extra.items():
            self.log(logs.eval_line(env_steps, labels, values, name))
        summary.update(extra)
        self.export(env_steps, state.actor.params, evals)
        return evals

    def _finish(self, state) -> Dict[str, object]:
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
        summary = logs.write_summary(self.run_dir, self.run_spec.labels, self.evals, wall, steps,
                                     self.steady.rate(), self.watch.known)
        return {"state": state, **summary}
