"""``python -m experiments.maze [--quick] [--out DIR]``: the Maze MDP study.

Writes into DIR (default ``results/maze``):
  maze.png                 the layout (Figure 1 analogue)
  learning_curves.png      Figure 2: four training distributions, 6 seeds
  fig4_sampled.png         Figure 4 heatmaps, visitation by counting rollouts
  fig4_exact.png           Figure 4 heatmaps, exact expected counts
  kappa_sweep.png          exact Theorem 5.2 check: TV vs kappa, log-log
  tv_curves.png            TV to d_post over iterations, FoDA weight variants
  results.md               all tables (returns, TV distances, slopes)
  results.json             the same numbers, machine-readable
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.maze import tabular as tb
from experiments.maze import analysis as an
from experiments.maze import plots
from experiments.maze import report
from experiments.maze.learners import (LEARNERS, LearnerConfig,
                                       learner_index, make_train)


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What one invocation runs.

    seeds: runs per learner for Figure 2 and Figure 4 (seed s uses
    PRNGKey(s)).  snapshots: Figure 4 iterations (the paper's 20, 80);
    extra_snapshots: further iterations reported as extras.  n_eval: episodes
    per rollout set when counting visitation; n_replay: replay episodes (of
    pi_j, j uniform in 0..k) for the in-batch scales.  curve_iterations: the
    iterations of the TV-over-iterations curves, with curve_n_eval and
    curve_n_replay episodes.  snapshot_learner: whose run
    Figure 4 and the kappa sweep look at.  kappas: exact-mode kappa grid.
    sensitivity: (kappa, n_updates) pairs re-run with sens_seeds seeds.
    """

    learner: LearnerConfig = LearnerConfig()
    seeds: int = 6
    snapshots: tuple = (20, 80)
    extra_snapshots: tuple = (40,)
    n_eval: int = 50000
    n_replay: int = 5000
    curve_iterations: tuple = tuple(range(0, 100, 5)) + (99,)
    curve_n_eval: int = 5000
    curve_n_replay: int = 1000
    snapshot_learner: str = "foda"
    kappas: tuple = tuple(np.logspace(0.0, 2.0, 9))
    sweep_snapshots: tuple = (20, 40)
    sensitivity: tuple = ((0.5, 100.0), (1.0, 30.0), (1.0, 100.0),
                          (1.0, float("inf")), (2.0, 30.0), (2.0, 100.0),
                          (2.0, float("inf")), (4.0, 100.0))
    sens_seeds: int = 30


QUICK = RunConfig(seeds=2, n_eval=2000, n_replay=300,
                  curve_iterations=(0, 20, 80), curve_n_eval=2000,
                  curve_n_replay=300, kappas=tuple(np.logspace(0, 2, 5)),
                  extra_snapshots=(), sweep_snapshots=(20,), sensitivity=())


def policies(log_pi) -> np.ndarray:
    """float32 log-policies [..., S, A] -> float64 policies, renormalised."""
    pi = np.exp(np.asarray(log_pi, np.float64))
    return pi / pi.sum(-1, keepdims=True)


def run_learners(maze, lcfg, train, n_seeds, seed0=0):
    """Runs every learner on seeds seed0 .. seed0 + n_seeds - 1.

    Returns (histories: learner -> history dict of NumPy arrays,
    curves: learner -> [n_seeds, n_iterations] exact expected returns).
    """
    keys = jnp.stack([jax.random.PRNGKey(seed0 + s) for s in range(n_seeds)])
    hists, curves = {}, {}
    for name in LEARNERS:
        hist = train(keys, jnp.int32(learner_index(name)), lcfg.hyper())
        hist = jax.tree.map(np.asarray, hist)
        hists[name] = hist
        curves[name] = tb.expected_returns(maze, policies(hist["log_pi"]),
                                           lcfg.horizon)
    return hists, curves


def figure4(maze, lcfg, hist, iterations, n_eval, n_replay, n_seeds):
    """Snapshots of one learner's runs: iteration -> version -> list over
    seeds of dict(dists=..., tv=..., eta=...), version in ('sampled',
    'exact'); eta is the variants' [eta, b, size] (``analysis.snapshot``)."""
    out = {}
    for k in iterations:
        out[k] = {"sampled": [], "exact": []}
        for s in range(n_seeds):
            key = jax.random.fold_in(jax.random.PRNGKey(10_000 + s), k)
            snap = an.snapshot(maze, lcfg.horizon, lcfg.kappa,
                               _seed(hist, s), k, key, n_eval, n_replay)
            for version in ("sampled", "exact"):
                out[k][version].append(dict(
                    dists=snap[version], tv=an.tv_to_post(snap[version]),
                    eta=snap["eta"]))
    return out


def _seed(hist, s) -> dict:
    """One seed's slice of a learner history."""
    return {name: v[s] for name, v in hist.items()}


def tv_curves(maze, lcfg, hist, iterations, n_eval, n_replay, n_seeds):
    """TV to d_post at every iteration of ``iterations``, for every seed.

    Returns version -> name -> [n_seeds, len(iterations)] float64 (names as
    ``analysis.tv_to_post``), from snapshots with fewer rollouts than
    Figure 4's (the exact version is exact but for the in-batch scales).
    """
    out = {"sampled": {}, "exact": {}}
    for s in range(n_seeds):
        for j, k in enumerate(iterations):
            key = jax.random.fold_in(jax.random.PRNGKey(20_000 + s), k)
            snap = an.snapshot(maze, lcfg.horizon, lcfg.kappa,
                               _seed(hist, s), k, key, n_eval, n_replay)
            for version in ("sampled", "exact"):
                for name, tv in an.tv_to_post(snap[version]).items():
                    arr = out[version].setdefault(
                        name, np.full((n_seeds, len(iterations)), np.nan))
                    arr[s, j] = tv
    return out


def exact_mode(maze, hist, iterations, kappas):
    """The kappa sweep at seed 0's snapshots: label -> sweep dict."""
    sweeps = {}
    kappas = np.asarray(kappas)
    for k in iterations:
        pi, Q = policies(hist["log_pi"][0, k]), hist["Q"][0, k]
        tv_pred, tv_on = an.kappa_sweep(maze, pi, Q, kappas)
        sweeps[f"iteration {k}"] = dict(
            kappas=kappas, tv_pred=tv_pred, tv_on=tv_on,
            slope_pred=an.loglog_slope(kappas, tv_pred),
            slope_on=an.loglog_slope(kappas, tv_on))
    return sweeps


def sensitivity(maze, lcfg, train, grid, n_seeds):
    """Re-runs the learners for each (kappa, n_updates) in ``grid`` on seeds
    100 .. 100 + n_seeds - 1; returns a list of (kappa, n_updates, curves)."""
    rows = []
    for kappa, n_updates in grid:
        cfg = dataclasses.replace(lcfg, kappa=kappa, n_updates=n_updates)
        _, curves = run_learners(maze, cfg, train, n_seeds, seed0=100)
        rows.append((kappa, n_updates, curves))
    return rows


def _heat_rows(fig4, version):
    """Seed 0's distributions and TVs per iteration, for the heatmaps."""
    return {k: dict(v[version][0]["dists"], tv=v[version][0]["tv"])
            for k, v in fig4.items()}


def run(rcfg: RunConfig, out: pathlib.Path, quick: bool) -> dict:
    """Runs everything, writes the figures and tables; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    maze = tb.make_maze()
    lcfg = rcfg.learner
    optimum = maze.exit_reward + maze.step_penalty * (
        tb.shortest_path_length(maze) - 1)
    train = make_train(maze, lcfg)
    hists, curves = run_learners(maze, lcfg, train, rcfg.seeds)
    hist = hists[rcfg.snapshot_learner]
    iterations = tuple(sorted(set(rcfg.snapshots) | set(rcfg.extra_snapshots)))
    fig4 = figure4(maze, lcfg, hist, iterations, rcfg.n_eval, rcfg.n_replay,
                   rcfg.seeds)
    curves_tv = tv_curves(maze, lcfg, hist, rcfg.curve_iterations,
                          rcfg.curve_n_eval, rcfg.curve_n_replay, rcfg.seeds)
    sweeps = exact_mode(maze, hist, rcfg.sweep_snapshots, rcfg.kappas)
    sens = sensitivity(maze, lcfg, train, rcfg.sensitivity, rcfg.sens_seeds)

    plots.plot_maze(maze, out / "maze.png")
    plots.plot_learning_curves(
        curves, optimum, out / "learning_curves.png",
        f"Figure 2 analogue: Q fitted under d ({rcfg.seeds} seeds, mean "
        "$\\pm$ 1 std)")
    for version in ("sampled", "exact"):
        plots.plot_heatmaps(
            maze, _heat_rows(fig4, version), out / f"fig4_{version}.png",
            f"Figure 4 analogue ({version}; seed 0 of the "
            f"{rcfg.snapshot_learner} learner)")
    plots.plot_kappa_sweep(sweeps, lcfg.kappa, out / "kappa_sweep.png")
    plots.plot_tv_curves(curves_tv, rcfg.curve_iterations, rcfg.seeds,
                         out / "tv_curves.png")

    summary = report.summarise(maze, rcfg, curves, fig4, sweeps, sens,
                               optimum, quick, time.time() - t0, curves_tv)
    (out / "results.md").write_text(report.markdown(summary))
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    return summary


def main(argv=None) -> dict:
    """Command-line entry point; returns the summary dict (see report)."""
    parser = argparse.ArgumentParser(prog="python -m experiments.maze",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="2 seeds, fewer evaluation episodes, no "
                             "sensitivity grid (well under a minute)")
    parser.add_argument("--out", default="results/maze",
                        help="output directory (default results/maze)")
    parser.add_argument("--kappa", type=float, default=None,
                        help="override the learners' KL coefficient kappa "
                             f"(default {LearnerConfig.kappa})")
    args = parser.parse_args(argv)
    rcfg = QUICK if args.quick else RunConfig()
    if args.kappa is not None:
        rcfg = dataclasses.replace(rcfg, learner=dataclasses.replace(
            rcfg.learner, kappa=args.kappa))
    summary = run(rcfg, pathlib.Path(args.out), args.quick)
    print(report.markdown(summary))
    return summary
