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
        return len(self.labels)


def stack_hypers(hs: Sequence[Hyper]) -> Hyper:
    """Stack R Hyper points into one Hyper with a leading run axis."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hs)


def chunk_summary(metrics: Dict[str, jax.Array]) -> Dict[str, np.ndarray]:
    """Per-run chunk means [R] of every metric; train_return from finished episodes."""
    m = {k: np.asarray(v) for k, v in metrics.items()}  # each [R, L]
    out = {k: v.mean(axis=1) for k, v in m.items() if k not in ("return_sum", "episodes_done")}
    done = m["episodes_done"].sum(axis=1)
    out["train_return"] = np.where(done > 0, m["return_sum"].sum(axis=1) / np.maximum(done, 1), np.nan)
    out["episodes"] = done
    return out


def nonfinite_message(bits: np.ndarray, labels, env_steps: int) -> Optional[str]:
    """One line naming the first run and losses that went non-finite, or None."""
    bad = np.flatnonzero(bits)
    if bad.size == 0:
        return None
    r = int(bad[0])
    names = [n for i, n in enumerate(T.LOSS_NAMES) if int(bits[r]) >> i & 1]
    return (f"non-finite {', '.join(names)} in run {r} ({labels[r]}) by env step {env_steps}; "
            f"stopped (last good checkpoint kept)")


class Logger:
    """metrics.csv (long format) plus TensorBoard events, in the run directory."""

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

    def close(self):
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


class Programs:
    """The jitted, run-vmapped functions of one RunSpec (compiled once each)."""

    def __init__(self, ag: Agent, chunk_iters: int, eval_episodes: int):
        self.init = jax.jit(jax.vmap(lambda k, h: T.init_state(ag, k, h)))
        self.chunk = jax.jit(jax.vmap(T.make_chunk(ag, chunk_iters)), donate_argnums=0)
        self.evaluate = jax.jit(jax.vmap(T.make_eval(ag, eval_episodes)))


def run(spec: RunSpec, run_dir: str, eval_every: int = 5_000, progress: bool = True,
        ckpt=None, state=None, log=print) -> Dict[str, object]:
    """Train every run of ``spec`` to cfg.total_steps env steps per run.

    ``ckpt`` (a foda_jax.checkpoint.Manager or None) saves at its interval and
    at the end; ``state`` resumes from a restored run-stacked TrainState.
    Returns a summary dict (final eval returns, wall time, env-steps/s).
    Raises NonFiniteError (after writing logs) if any loss went non-finite.
    """
    cfg = spec.cfg
    ag = build(cfg)
    os.makedirs(run_dir, exist_ok=True)
    iters_total = max(1, cfg.total_steps // cfg.num_envs)
    chunk_iters = max(1, min(cfg.chunk_steps // cfg.num_envs, iters_total))
    progs = Programs(ag, chunk_iters, cfg.eval_episodes)
    resumed = state is not None
    state = state if resumed else progs.init(spec.keys, spec.hypers)
    logger = Logger(run_dir, spec.labels, append=resumed)
    eval_key = jax.random.fold_in(spec.keys[0], 12345)
    it = int(np.asarray(state.step).reshape(-1)[0])
    xs, ys, t0, steps0, evals = [], [], time.time(), it, None
    t_first, it_first = None, it
    bar = _progress_bar(progress, iters_total * cfg.num_envs, it * cfg.num_envs)
    if bar is not None and log is print:
        log = bar.write
    try:
        while it < iters_total:
            state, metrics = progs.chunk(state)
            it += chunk_iters
            env_steps = it * cfg.num_envs
            summary = chunk_summary(metrics)
            msg = nonfinite_message(np.asarray(state.nonfinite), spec.labels, env_steps)
            if msg is not None:
                logger.write(env_steps, summary, None)
                raise NonFiniteError(msg)
            due = (env_steps // eval_every) != ((env_steps - chunk_iters * cfg.num_envs) // eval_every)
            evals = None
            if due or it >= iters_total:
                keys = jax.random.split(jax.random.fold_in(eval_key, it), spec.num_runs)
                evals = np.asarray(progs.evaluate(state.actor.params, keys))
                xs.append(env_steps), ys.append(float(np.mean(evals)))
                log(f"env_steps {env_steps:>9d}  eval_return {np.mean(evals):9.2f} "
                    f"(+- {np.std(evals):.2f} over {spec.num_runs} runs)")
            logger.write(env_steps, summary, evals)
            if t_first is None:  # rates exclude the first chunk, which compiles
                t_first, it_first = time.time(), it
            rate = (it - it_first) * cfg.num_envs * spec.num_runs / max(time.time() - t_first, 1e-9)
            _advance(bar, chunk_iters * cfg.num_envs, rate)
            if ckpt is not None:
                ckpt.maybe_save(env_steps, state, force=it >= iters_total)
    finally:
        logger.close()
        if bar is not None:
            bar.close()
    wall = time.time() - t0
    if xs:
        log(ascii_curve(xs, ys))
    summary = {"final_eval": [float(x) for x in evals] if evals is not None else None,
               "wall_s": wall, "env_steps_per_s": (it - steps0) * cfg.num_envs * spec.num_runs / wall}
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"labels": spec.labels, **summary}, f, indent=1, default=str)
    return {"state": state, **summary}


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
