"""Host loop around the jitted scan: chunks, progress, evaluation, logging.

One program runs R runs at once (seeds x methods x swept scalars): the
TrainState has a leading run axis made by ``jax.vmap``. The driver calls the
jitted chunk (``chunk_steps`` env steps per run), reads back
chunk-averaged metrics, evaluates, writes ``metrics.csv`` (long format, one
row per run and chunk) and TensorBoard events, and stops with a clear
message if a loss went non-finite.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import sys
import time
import warnings
from typing import Dict, List, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import train as T
from foda_jax.agent import Agent, build
from foda_jax.config import Config, Hyper


class NonFiniteError(RuntimeError):
    """A loss or weight became NaN/Inf; carries the one-line message."""


@dataclasses.dataclass
class RunSpec:
    """What to run: R labelled runs, each with its own key and Hyper point."""

    cfg: Config
    labels: List[Dict[str, object]]  # e.g. {"method": "foda", "seed": 0, "eta0": 10}
    hypers: Hyper  # stacked, leading axis R
    keys: jax.Array  # [R] PRNG keys

    @property
    def num_runs(self) -> int:
        """R, the number of runs."""
        return len(self.labels)


def stack_hypers(hs: Sequence[Hyper]) -> Hyper:
    """Stack R Hyper points into one Hyper with a leading run axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hs)


def chunk_summary(metrics: Dict[str, jax.Array]) -> Dict[str, np.ndarray]:
    """Per-run chunk means [R] of every metric; train_return from finished episodes."""
    m = {k: np.asarray(v) for k, v in metrics.items()}  # each [R, L]
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN before learning starts
        out = {k: np.nanmean(v, axis=1) for k, v in m.items() if k not in ("return_sum", "episodes_done")}
    done = m["episodes_done"].sum(axis=1)
    out["train_return"] = np.where(done > 0, m["return_sum"].sum(axis=1) / np.maximum(done, 1), np.nan)
    out["episodes"] = done
    return out


def nonfinite_message(bits: np.ndarray, labels, env_steps: int, metrics=None, start_steps: int = 0,
                      num_envs: int = 1, last_good: Optional[int] = -1,
                      warmup_steps: int = 0) -> Optional[str]:
    """One line naming the first run, the losses and the env step that went non-finite, or None.

    With the chunk's per-iteration ``metrics`` ([R, L] arrays) and the env
    step ``start_steps`` the chunk began at, the step is exact and the losses
    named first are those non-finite at that step (others of the chunk follow
    as "then also"); otherwise the chunk's end is named. ``last_good`` is the
    newest checkpoint's env step (None: no checkpoint saved; -1: not known).
    Iterations before ``warmup_steps`` (whose metrics are NaN: nothing was
    learnt yet) are not counted.
    """
    bad = np.flatnonzero(bits)
    if bad.size == 0:
        return None
    r = int(bad[0])
    names = [n for i, n in enumerate(T.LOSS_NAMES) if int(bits[r]) >> i & 1]
    skip = max(0, -(-(warmup_steps - start_steps) // num_envs))  # warm-up iterations in this chunk
    firsts = _first_bad_iterations(metrics, r, names, skip)
    if firsts:
        first = min(firsts.values())
        now = [n for n in names if firsts.get(n) == first]
        later = [n for n in names if n not in now]
        where = f"at env step {start_steps + (first + 1) * num_envs}"
        where += f" (then also {', '.join(later)})" if later else ""
    else:
        now, where = names, f"by env step {env_steps}"
    kept = ("last good checkpoint kept" if last_good == -1 else "no checkpoint saved"
            if last_good is None else f"last good checkpoint: env step {last_good}")
    return f"non-finite {', '.join(now)} in run {r} ({labels[r]}) {where}; stopped ({kept})"


def _first_bad_iterations(metrics, r: int, names, skip: int = 0) -> Dict[str, int]:
    """name -> index (within the chunk) of run r's first iteration from ``skip`` on that is non-finite."""
    out: Dict[str, int] = {}
    for n in names if metrics is not None else ():
        x = metrics.get("w_mean" if n == "weights" else n)
        if x is not None:
            idx = np.flatnonzero(~np.isfinite(np.asarray(x)[r][skip:])) + skip
            if idx.size:
                out[n] = int(idx[0])
    return out


def check_memory(cfg: Config, num_runs: int, spec=None) -> int:
    """Refuse (ConfigError) replay buffers that cannot fit the device; returns their bytes.

    Estimated before anything is allocated: ``replay.nbytes`` of one run
    times ``num_runs``, against :func:`foda_jax.runinfo.device_memory_bytes`.
    """
    from foda_jax import envs, replay, runinfo
    from foda_jax.agent import env_kwargs
    from foda_jax.config import ConfigError

    spec = spec if spec is not None else envs.make(cfg.env, **env_kwargs(cfg))
    per_run = replay.nbytes(T.example_transition(spec), cfg.buffer_size)
    need = per_run * num_runs
    have, where = runinfo.device_memory_bytes()
    if have is not None and need > have:
        hb = runinfo.human_bytes
        raise ConfigError(f"replay buffers need {hb(need)} ({num_runs} run(s) x {cfg.buffer_size} slots x "
                          f"{per_run // cfg.buffer_size} B) but {where} has {hb(have)}; "
                          f"lower --buffer-size or the number of runs")
    return need


class Logger:
    """metrics.csv (long format), timing.csv and TensorBoard events, in the run directory."""

    def __init__(self, run_dir: str, labels, append: bool = False):
        self.run_dir, self.labels = run_dir, labels
        self.path = os.path.join(run_dir, "metrics.csv")
        self.fields: Optional[List[str]] = None
        if append and os.path.exists(self.path):
            with open(self.path) as f:
                self.fields = next(csv.reader(f), None)
        try:
            from tensorboardX import SummaryWriter
            self.tb = SummaryWriter(os.path.join(run_dir, "tb"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def write(self, env_steps: int, summary: Dict[str, np.ndarray], evals: Optional[np.ndarray]):
        """Append one row per run for this chunk."""
        rows = []
        for r, lab in enumerate(self.labels):
            row = {"run": r, **lab, "env_steps": env_steps,
                   "eval_return": float(evals[r]) if evals is not None else ""}
            row.update({k: float(v[r]) for k, v in sorted(summary.items())})
            rows.append(row)
            if self.tb is not None:
                for k, v in row.items():
                    if isinstance(v, float) and np.isfinite(v):
                        self.tb.add_scalar(f"run{r}/{k}", v, env_steps)
        new = self.fields is None
        if new:
            self.fields = list(rows[0])
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows(rows)

    def timing(self, env_steps: int, steps: int, chunk_s: float, eval_s: float, save_s: float):
        """Append one row to timing.csv: where this chunk's wall time went.

        ``steps`` env steps over all runs took ``chunk_s`` seconds (the first
        chunk includes compilation), then ``eval_s`` evaluating (0 if no
        eval) and ``save_s`` checkpointing (0 if none). Kept apart from
        metrics.csv, whose rows are reproducible bit for bit.
        """
        path = os.path.join(self.run_dir, "timing.csv")
        new = not os.path.exists(path)
        with open(path, "a") as f:
            if new:
                f.write("env_steps,chunk_s,env_steps_per_s,eval_s,save_s\n")
            f.write(f"{env_steps},{chunk_s:.3f},{steps / max(chunk_s, 1e-9):.1f},{eval_s:.3f},{save_s:.3f}\n")

    def close(self):
        """Flush and close the TensorBoard writer."""
        if self.tb is not None:
            self.tb.close()


def ascii_curve(xs: Sequence[int], ys: Sequence[float], width: int = 60, height: int = 12) -> str:
    """A small text plot of ys against xs (the learning curve in the terminal)."""
    ys = np.asarray(ys, float)
    if ys.size == 0 or not np.isfinite(ys).any():
        return "(no evaluations)"
    lo, hi = np.nanmin(ys), np.nanmax(ys)
    hi = hi if hi > lo else lo + 1.0
    cols = np.linspace(0, len(ys) - 1, min(width, len(ys))).round().astype(int)
    grid = [[" "] * len(cols) for _ in range(height)]
    for c, i in enumerate(cols):
        if np.isfinite(ys[i]):
            grid[height - 1 - int(round((ys[i] - lo) / (hi - lo) * (height - 1)))][c] = "*"
    lines = [f"{hi:10.1f} |" + "".join(grid[0])]
    lines += ["           |" + "".join(g) for g in grid[1:-1]]
    lines += [f"{lo:10.1f} |" + "".join(grid[-1]), "           +" + "-" * len(cols),
              f"            env steps {xs[0]} .. {xs[-1]}"]
    return "\n".join(lines)


def warmup_ends_inside_a_chunk(cfg: Config, chunk_iters: int) -> bool:
    """Whether the first learning iteration falls strictly inside a chunk (chunks end on
    multiples of ``chunk_iters``): then the driver keeps the chunk with the warm-up test."""
    return T.first_learning_iter(cfg) % chunk_iters != 0


def run_phase(cfg: Config, it: int, n: int, chunk_iters: int) -> str:
    """The :data:`train.PHASES` entry the driver compiles iterations ``[it, it + n)`` in.

    "warmup" while the chunk is all warm-up; after it "learning" (no warm-up
    test) if warm-up ends at a chunk boundary, else "any" from the chunk it
    ends in on: one learning program per chunk length, never two.
    """
    phase = T.chunk_phase(cfg, it, n)
    if phase == "learning" and warmup_ends_inside_a_chunk(cfg, chunk_iters):
        return "any"
    return phase


class Programs:
    """The jitted, run-vmapped functions of one RunSpec (compiled once each).

    ``chunk`` runs ``chunk_iters`` iterations, testing the warm-up at each
    (the driver runs :func:`run_phase`'s ``chunk_of``);
    ``chunk_of(n, phase)`` any length and :data:`train.PHASES` entry
    (compiled on first use: a run's last, shorter chunk; the bench's
    warm-up-only and learning-only chunks).
    """

    def __init__(self, ag: Agent, chunk_iters: int, eval_episodes: int):
        self.ag, self.chunk_iters = ag, chunk_iters
        self.init = jax.jit(jax.vmap(lambda k, h: T.init_state(ag, k, h)))
        self._chunks = {}
        self.chunk = self.chunk_of(chunk_iters)
        self.evaluate = jax.jit(jax.vmap(T.make_eval(ag, eval_episodes)))

    def _make_chunk(self, n: int, phase: str):
        """The jitted chunk of ``n`` iterations in ``phase`` (a subclass shards it)."""
        return jax.jit(jax.vmap(T.make_chunk(self.ag, n, T.RUN_AXIS, phase), axis_name=T.RUN_AXIS),
                       donate_argnums=0)

    def chunk_of(self, n: int, phase: str = "any"):
        """The jitted chunk of ``n`` iterations in ``phase`` (see :func:`train.make_chunk`)."""
        if (n, phase) not in self._chunks:
            self._chunks[n, phase] = self._make_chunk(n, phase)
        return self._chunks[n, phase]


def run(spec: RunSpec, run_dir: str, eval_every: int = 5_000, progress: bool = True,
        ckpt=None, state=None, log=print, devices=None) -> Dict[str, object]:
    """Train every run of ``spec`` to cfg.total_steps env steps per run.

    Chunks end on multiples of ``cfg.chunk_steps`` (and at the end), so a
    resumed run cuts its chunks where an uninterrupted one does. ``ckpt``
    (a foda_jax.checkpoint.Manager or None) saves at its interval and at the
    end; ``state`` resumes from a restored run-stacked TrainState. Returns a
    summary dict (final eval returns, wall time, env-steps/s). Raises
    NonFiniteError (after writing logs, without saving) if a loss went
    non-finite, and ConfigError if the replay buffers cannot fit in memory.
    ``devices`` (None = all, or an int): the run axis is sharded over them
    (foda_jax.sharding.ShardedPrograms; ValueError if they do not divide R).
    """
    from foda_jax.sharding import ShardedPrograms

    cfg = spec.cfg
    ag = build(cfg)
    progs = ShardedPrograms(ag, max(1, cfg.chunk_steps // cfg.num_envs), cfg.eval_episodes, devices,
                            num_runs=spec.num_runs)
    if state is None:
        check_memory(cfg, spec.num_runs // progs.num_devices, ag.spec)
    os.makedirs(run_dir, exist_ok=True)
    iters_total = max(1, cfg.total_steps // cfg.num_envs)
    resumed = state is not None
    state = state if resumed else progs.init(spec.keys, spec.hypers)
    logger = Logger(run_dir, spec.labels, append=resumed)
    it = int(np.asarray(state.step).reshape(-1)[0])
    loop = _Loop(spec, progs, eval_every, it, log)
    tail = iters_total % progs.chunk_iters
    if tail and iters_total > progs.chunk_iters:
        log(f"note: the last chunk is {tail * cfg.num_envs} env steps, shorter than the others "
            f"({progs.chunk_iters * cfg.num_envs}), and compiles its own program; a --chunk-steps whose "
            f"iterations divide the run's {iters_total} avoids that")
    if it < T.first_learning_iter(cfg) < iters_total and warmup_ends_inside_a_chunk(cfg, progs.chunk_iters):
        log(f"note: warm-up ({cfg.warmup_steps} env steps) ends inside a chunk, so every learning chunk "
            f"tests for it (about 4% slower on a GPU, docs/performance.md); a --warmup that is a multiple "
            f"of --chunk-steps ({progs.chunk_iters * cfg.num_envs}) avoids that")
    bar = _progress_bar(progress, iters_total * cfg.num_envs, it * cfg.num_envs)
    if bar is not None and log is print:
        loop.log = bar.write
    try:
        while loop.it < iters_total:
            state = loop.step(state, iters_total, logger, ckpt)
            _advance(bar, loop.last_n * cfg.num_envs, loop.rate())
    finally:
        logger.close()
        if bar is not None:
            bar.close()
    return loop.finish(run_dir, state)


class SteadyRate:
    """Env steps per second of work whose program had already compiled in this process.

    ``add(program, ...)`` once per chunk: the first chunk of each ``program``
    (the driver: its length in iterations and its phase, so a run's
    shorter last chunk and its first learning chunk count as new) compiles,
    so its steps and seconds are left out; so is the first evaluation's time. Later evaluations and every save count as
    overhead of the steps around them.
    """

    def __init__(self):
        self.programs, self.evaluated, self.steps, self.seconds = set(), False, 0, 0.0

    def add(self, program, steps: int, chunk_s: float, eval_s: float = 0.0, save_s: float = 0.0,
            evaluated: bool = False) -> None:
        """Count one chunk of ``steps`` env steps (all runs) and where its wall time went."""
        if program in self.programs:
            self.steps, self.seconds = self.steps + steps, self.seconds + chunk_s
        self.programs.add(program)
        self.seconds += (eval_s if self.evaluated else 0.0) + save_s
        self.evaluated = self.evaluated or evaluated

    def rate(self) -> Optional[float]:
        """The steady env-steps/s, or None while every chunk has compiled."""
        return self.steps / max(self.seconds, 1e-9) if self.steps else None


class _Loop:
    """The host loop's bookkeeping: one call of :meth:`step` per chunk."""

    def __init__(self, spec: RunSpec, progs: Programs, eval_every: int, it: int, log):
        self.spec, self.progs, self.eval_every, self.log = spec, progs, eval_every, log
        self.cfg = spec.cfg
        self.it = self.it0 = it
        # each run's eval episodes derive from its own key and the step only
        self.eval_keys = jax.vmap(lambda k: jax.random.fold_in(k, 12345))(spec.keys)
        self.xs, self.ys, self.evals, self.t0, self.last_n = [], [], None, time.time(), 0
        self.poisoned = False
        self.steady = SteadyRate()

    def step(self, state, iters_total: int, logger: "Logger", ckpt):
        """Run one chunk to the next boundary; stop on non-finite, eval, log, checkpoint."""
        cfg, c = self.cfg, self.progs.chunk_iters
        n = min((self.it // c + 1) * c, iters_total) - self.it
        state = self._maybe_poison(state)
        prev = self.it * cfg.num_envs
        t0 = time.time()
        phase = run_phase(cfg, self.it, n, c)
        state, metrics = self.progs.chunk_of(n, phase)(state)
        self.it, self.last_n = self.it + n, n
        env_steps = self.it * cfg.num_envs
        summary = chunk_summary(metrics)  # blocks until the chunk is done
        t1 = time.time()
        bits = np.asarray(state.nonfinite)
        if bits.any():
            last = None if ckpt is None else ckpt.latest_step() if hasattr(ckpt, "latest_step") else -1
            msg = nonfinite_message(bits, self.spec.labels, env_steps, metrics, prev, cfg.num_envs, last,
                                    cfg.warmup_steps)
            logger.write(env_steps, summary, None)
            raise NonFiniteError(msg)
        final = self.it >= iters_total
        self.evals = self._evaluate(state, env_steps) if final or _crossed(prev, env_steps, self.eval_every) else None
        t2 = time.time()
        logger.write(env_steps, summary, self.evals)
        saved = ckpt is not None and ckpt.maybe_save(env_steps, state, force=final)
        t3 = time.time()
        steps, save_s = n * cfg.num_envs * self.spec.num_runs, t3 - t2 if saved else 0.0
        logger.timing(env_steps, steps, t1 - t0, t2 - t1, save_s)
        self.steady.add((n, phase), steps, t1 - t0, t2 - t1, save_s, evaluated=self.evals is not None)
        return state

    def _maybe_poison(self, state):
        """The debug_nan_at_step test hook: NaN every stored reward once the step is reached."""
        k = self.cfg.debug_nan_at_step
        if k < 0 or self.poisoned or self.it * self.cfg.num_envs < k:
            return state
        self.poisoned = True
        data = state.replay.data
        return state.replace(replay=state.replay.replace(
            data=data.replace(reward=jnp.full_like(data.reward, jnp.nan))))

    def _evaluate(self, state, env_steps: int) -> np.ndarray:
        keys = jax.vmap(lambda k: jax.random.fold_in(k, self.it))(self.eval_keys)
        evals = np.asarray(self.progs.evaluate(state.actor.params, keys))
        self.xs.append(env_steps), self.ys.append(float(np.mean(evals)))
        self.log(f"env_steps {env_steps:>9d}  eval_return {np.mean(evals):9.2f} "
                 f"(+- {np.std(evals):.2f} over {self.spec.num_runs} runs)")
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
        if self.xs:
            self.log(ascii_curve(self.xs, self.ys))
        evals = self.evals
        summary = {"final_eval": [float(x) for x in evals] if evals is not None else None, "wall_s": wall,
                   "env_steps_per_s": (self.it - self.it0) * self.cfg.num_envs * self.spec.num_runs / wall,
                   "steady_env_steps_per_s": self.steady.rate()}
        with open(os.path.join(run_dir, "summary.json"), "w") as f:
            json.dump({"labels": self.spec.labels, **summary}, f, indent=1, default=str)
        return {"state": state, **summary}


def _crossed(prev: int, now: int, every: int) -> bool:
    """Whether (prev, now] contains a multiple of ``every`` (never, if every <= 0)."""
    return every > 0 and now // every != prev // every


def _progress_bar(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", file=sys.stderr, dynamic_ncols=True)


def _advance(bar, n: int, rate: float):
    if bar is not None:
        bar.update(n)
        if rate > 0:
            bar.set_postfix_str(f"{rate:,.0f} env-steps/s (all runs)")
