"""What a run writes and reports: metrics.csv, timing.csv, summary.json, the text curve,
chunk boundaries, when to evaluate, and the one-line non-finite message.

Shared by the scan loop (:mod:`foda_jax.runner.loop`) and the host loop
(:mod:`foda_jax.runner.host_loop`), so both cut their chunks, evaluate and
log alike.
"""
from __future__ import annotations

import csv
import os
import warnings
from typing import Dict, List, Optional, Sequence

import jax
import numpy as np

from foda_jax import train
from foda_jax.config import Config
from foda_jax.runner import atomic


iters_total = train.iters_total  # a run's scan iterations: defined with the scan it counts


def chunk_iters(cfg: Config) -> int:
    """Iterations of a full chunk (``chunk_steps`` env steps), at least 1."""
    return max(1, cfg.chunk_steps // cfg.num_envs)


def chunk_length(it: int, chunk: int, total: int) -> int:
    """Iterations from ``it`` to the next chunk boundary: chunks end on multiples of ``chunk``
    and at ``total``, so a resumed run cuts its chunks where an uninterrupted one does."""
    return min((it // chunk + 1) * chunk, total) - it


def eval_due(prev: int, now: int, every: int) -> bool:
    """Whether the env steps (prev, now] contain a multiple of ``every`` (never, if every <= 0)."""
    return every > 0 and now // every != prev // every


class NonFiniteError(RuntimeError):
    """A loss or weight became NaN/Inf; carries the one-line message."""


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
    names = [n for i, n in enumerate(train.LOSS_NAMES) if int(bits[r]) >> i & 1]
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


def write_summary(run_dir: str, run_labels, evals: Optional[np.ndarray], wall_s: float, env_steps: int,
                  steady: Optional[float]) -> Dict[str, object]:
    """Write ``run_dir/summary.json`` and return it (without the labels).

    ``final_eval``: the last evaluation's returns [R] (None if none);
    ``env_steps_per_s``: ``env_steps`` (all runs) over ``wall_s`` (compiles
    included); ``steady_env_steps_per_s``: :class:`SteadyRate`'s.
    """
    summary = {"final_eval": [float(x) for x in evals] if evals is not None else None, "wall_s": wall_s,
               "env_steps_per_s": env_steps / max(wall_s, 1e-9), "steady_env_steps_per_s": steady}
    atomic.write_json(os.path.join(run_dir, "summary.json"), {"labels": run_labels, **summary})
    return summary


class SteadyRate:
    """Env steps per second of work whose program had already compiled in this process.

    ``add(program, ...)`` once per chunk: the first chunk of each ``program``
    (the scan loop: its length in iterations and its phase, so a run's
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
