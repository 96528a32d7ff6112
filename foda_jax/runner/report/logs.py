"""What a run writes and reports: metrics.csv, timing.csv, summary.json, TensorBoard and
W&B scalars, the console's per-group lines and text curve, chunk boundaries, when to
evaluate.

A program may hold SAC and FoDA runs (and several eta0 or T values) side by
side: the console summarises the eval returns per group (one method at one
grid point, :func:`foda_jax.runner.report.names.group_name`: ``sac``,
``foda_eta0-5``), never one mean over all, and the curve draws one series
per group.

Shared by the scan loop (:mod:`foda_jax.runner.loop`) and the host loop
(:mod:`foda_jax.runner.host_loop`), so both cut their chunks, evaluate and
log alike.
"""
from __future__ import annotations

import csv
import os
import sys
import time
import warnings
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import jax
import numpy as np

from foda_jax import train
from foda_jax.config import Config
from foda_jax.runner.report import names
from foda_jax.runner.rundir import atomic
from foda_jax.runner.rundir.runinfo import config_dict
from foda_jax.runner.report.tensorboard import RunWriters


iters_total = train.iters_total  # a run's scan iterations: defined with the scan it counts


def chunk_iters(cfg: Config, chunk_steps: int) -> int:
    """Iterations of a full chunk of ``chunk_steps`` env steps (``RunOptions.chunk_steps``), at least 1."""
    return max(1, chunk_steps // cfg.num_envs)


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


class Logger:
    """metrics.csv (long format), timing.csv, TensorBoard events per run and, optionally, W&B.

    ``cfg``: the program's Config (written into each run's TensorBoard hparams
    and text); ``tracker``: a :class:`foda_jax.runner.report.tracking.WandbTracker`
    or None; ``say``: prints the one-line note when tensorboardX is missing.
    """

    def __init__(self, run_dir: str, labels, append: bool = False, cfg: Optional[Config] = None,
                 tracker=None, say=print):
        self.run_dir, self.labels = run_dir, labels
        self.path = os.path.join(run_dir, "metrics.csv")
        self.fields: Optional[List[str]] = None
        if append and os.path.exists(self.path):
            with open(self.path) as f:
                self.fields = next(csv.reader(f), None)
        self.sinks = [RunWriters(run_dir, labels, config_dict(cfg) if cfg is not None else None, say=say)]
        if tracker is not None:
            self.sinks.append(tracker)

    def write(self, env_steps: int, summary: Dict[str, np.ndarray], evals: Optional[np.ndarray],
              diverged_at: Optional[np.ndarray] = None):
        """Append one row per run for this chunk (and its scalars to TensorBoard / W&B).

        ``diverged_at`` [R]: the env step at which each run diverged (-1: not), written as the
        ``diverged_at`` column (empty while the run has not; :mod:`foda_jax.runner.diverge`).
        """
        rows = []
        for r, lab in enumerate(self.labels):
            row = {"run": r, **lab, "env_steps": env_steps,
                   "eval_return": float(evals[r]) if evals is not None else "",
                   "diverged_at": int(diverged_at[r]) if diverged_at is not None and diverged_at[r] >= 0 else ""}
            row.update({k: float(v[r]) for k, v in sorted(summary.items())})
            rows.append(row)
        per_run = {k: np.asarray(v, float) for k, v in summary.items()}
        if evals is not None:
            per_run["eval_return"] = np.asarray(evals, float)
        for sink in self.sinks:
            sink.scalars(env_steps, per_run)
        new = self.fields is None
        if new:
            self.fields = list(rows[0])
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows(rows)

    def timing(self, env_steps: int, steps: int, chunk_s: float, eval_s: float, save_s: float):
        """Append one row to timing.csv: where this chunk's wall time went (and ``speed/`` scalars).

        ``steps`` env steps over all runs took ``chunk_s`` seconds (the first
        chunk includes compilation), then ``eval_s`` evaluating (0 if no
        eval) and ``save_s`` checkpointing (0 if none). Kept apart from
        metrics.csv, whose rows are reproducible bit for bit.
        """
        path = os.path.join(self.run_dir, "timing.csv")
        new = not os.path.exists(path)
        rate = steps / max(chunk_s, 1e-9)
        with open(path, "a") as f:
            if new:
                f.write("env_steps,chunk_s,env_steps_per_s,eval_s,save_s\n")
            f.write(f"{env_steps},{chunk_s:.3f},{rate:.1f},{eval_s:.3f},{save_s:.3f}\n")
        for sink in self.sinks:
            sink.speed(env_steps, {"env_steps_per_s": rate, "chunk_s": chunk_s, "eval_s": eval_s,
                                   "save_s": save_s})

    def save_and_time(self, ckpt, env_steps: int, state, force: bool, steps: int, chunk_s: float,
                      eval_s: float) -> float:
        """Checkpoint if due (``ckpt.maybe_save``), then append the chunk's timing row; returns save_s.

        The row is written also when the save raises (a ``--max-minutes`` pause
        saves, then raises Paused), so the last chunk of a paused run keeps its
        timing. save_s is 0 when nothing was saved.
        """
        t0, saved = time.time(), None
        try:
            saved = ckpt is not None and ckpt.maybe_save(env_steps, state, force=force)
        finally:  # saved is None only when maybe_save raised, after its save
            save_s = time.time() - t0 if saved is not False else 0.0
            self.timing(env_steps, steps, chunk_s, eval_s, save_s)
        return save_s

    def close(self):
        """Flush and close the TensorBoard writers and the tracker."""
        for sink in self.sinks:
            sink.close()


MARKERS = "*o+x#@%&"


def group_names(labels: Sequence[Mapping[str, object]]) -> List[str]:
    """The group of every run: its name without the seed."""
    return [names.group_name(lab, labels) for lab in labels]


def group_stats(labels: Sequence[Mapping[str, object]], values: Sequence[float]) -> List[Tuple[str, float, float, int]]:
    """(group, mean, std, runs) of ``values`` [R] per group, in order of first appearance (NaNs left out)."""
    groups = group_names(labels)
    values = np.asarray(values, float).reshape(-1)
    out = []
    for g in dict.fromkeys(groups):
        v = values[[i for i, n in enumerate(groups) if n == g]]
        v = v[np.isfinite(v)]
        out.append((g, float(np.mean(v)) if v.size else float("nan"),
                    float(np.std(v)) if v.size else float("nan"), int(v.size)))
    return out


def eval_line(env_steps: int, labels, evals, metric: str = "eval_return") -> str:
    """One console line: ``metric``'s mean +- std over each group's runs at ``env_steps``."""
    parts = [f"{g} {m:.2f} +- {s:.2f} ({n} run{'s' if n != 1 else ''})"
             for g, m, s, n in group_stats(labels, evals)]
    return f"env_steps {env_steps:>9d}  {metric}  " + " | ".join(parts)


def group_means(labels, evals) -> Dict[str, float]:
    """group -> mean of ``evals`` [R] over the group's runs."""
    return {g: m for g, m, _, _ in group_stats(labels, evals)}


class GroupCurve:
    """Each group's mean eval return at every evaluation, for the text curve at the end of a run."""

    def __init__(self, labels):
        self.labels, self.xs = labels, []
        self.ys: Dict[str, List[float]] = {g: [] for g in dict.fromkeys(group_names(labels))}

    def add(self, env_steps: int, evals) -> None:
        """Record one evaluation's returns [R]."""
        self.xs.append(int(env_steps))
        for g, mean, _, _ in group_stats(self.labels, evals):
            self.ys[g].append(mean)

    def text(self) -> str:
        """The curve (:func:`ascii_curves`), or "" before any evaluation."""
        return ascii_curves(self.xs, self.ys) if self.xs else ""


def ascii_curves(xs: Sequence[int], series: Mapping[str, Sequence[float]], width: int = 60,
                 height: int = 12) -> str:
    """A small text plot of each series (group -> ys, one y per x) against xs, one marker per group."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ys = {g: np.asarray(v, float) for g, v in series.items()}
        every = np.concatenate([v for v in ys.values()]) if ys else np.zeros(0)
    if every.size == 0 or not np.isfinite(every).any():
        return "(no evaluations)"
    lo, hi = np.nanmin(every), np.nanmax(every)
    hi = hi if hi > lo else lo + 1.0
    cols = np.linspace(0, len(xs) - 1, min(width, len(xs))).round().astype(int)
    grid = [[" "] * len(cols) for _ in range(height)]
    marks = [MARKERS[i % len(MARKERS)] for i in range(len(ys))]
    for (g, v), mark in zip(ys.items(), marks):
        for c, i in enumerate(cols):
            if i < len(v) and np.isfinite(v[i]):
                grid[height - 1 - int(round((v[i] - lo) / (hi - lo) * (height - 1)))][c] = mark
    lines = [f"{hi:10.1f} |" + "".join(grid[0])]
    lines += ["           |" + "".join(row) for row in grid[1:-1]]
    lines += [f"{lo:10.1f} |" + "".join(grid[-1]), "           +" + "-" * len(cols),
              f"            env steps {xs[0]} .. {xs[-1]}"]
    lines.append("            " + "  ".join(f"{m} {g}" for g, m in zip(ys, marks)))
    return "\n".join(lines)


class Progress:
    """A tqdm bar over env steps per run with ONE rate (env-steps/s over all runs, compiles left
    out) and the time left at that rate; on stderr."""

    FORMAT = "{l_bar}{bar}| {n_fmt}/{total_fmt} env steps per run [{elapsed}{postfix}]"

    def __init__(self, total: int, initial: int, num_runs: int):
        from tqdm import tqdm

        self.num_runs = num_runs
        self.bar = tqdm(total=total, initial=initial, file=sys.stderr, dynamic_ncols=True,
                        bar_format=self.FORMAT)

    def advance(self, n: int, rate: Optional[float]) -> None:
        """``n`` more env steps per run; ``rate``: the steady env-steps/s of all runs (None or 0: unknown yet)."""
        from tqdm import tqdm

        self.bar.update(n)
        if rate:
            left = max(0, self.bar.total - self.bar.n) * self.num_runs / rate
            self.bar.set_postfix_str(f"{rate:,.0f} env-steps/s (all runs), {tqdm.format_interval(left)} left")

    def write(self, text: str) -> None:
        """Print a line above the bar."""
        self.bar.write(text)

    def close(self) -> None:
        """End the bar."""
        self.bar.close()


def progress_bar(enabled: bool, total: int, initial: int, num_runs: int = 1) -> Optional[Progress]:
    """A :class:`Progress` over ``total`` env steps per run (from ``initial``), or None if not ``enabled``."""
    return Progress(total, initial, num_runs) if enabled else None


def advance(bar: Optional[Progress], n: int, rate: Optional[float]) -> None:
    """:meth:`Progress.advance` when there is a bar."""
    if bar is not None:
        bar.advance(n, rate)


def write_summary(run_dir: str, run_labels, evals: Optional[np.ndarray], wall_s: float, env_steps: int,
                  steady: Optional[float], diverged_at: Optional[np.ndarray] = None) -> Dict[str, object]:
    """Write ``run_dir/summary.json`` and return it (without the labels).

    ``final_eval``: the last evaluation's returns [R] (None if none);
    ``diverged_at``: per run, the env step at which it diverged and was frozen
    (``diverged_at`` [R] given, -1: it did not), None where it did not;
    ``env_steps_per_s``: ``env_steps`` (all runs) over ``wall_s`` (compiles
    included); ``steady_env_steps_per_s``: :class:`SteadyRate`'s.
    """
    at = np.full(len(run_labels), -1) if diverged_at is None else np.asarray(diverged_at).reshape(-1)
    summary = {"final_eval": [float(x) for x in evals] if evals is not None else None,
               "diverged_at": [int(x) if x >= 0 else None for x in at], "wall_s": wall_s,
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
