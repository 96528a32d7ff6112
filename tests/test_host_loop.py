"""foda_jax.runner.host_loop: host-stepped envs feeding the jitted, run-vmapped learning.

* MetaWorld ``reach`` (skipped without metaworld): the adapter steps, reports
  success, and the host loop trains 2 runs (one host env each) with finite losses.
* pendulum stepped "on the host" (a jitted env behind the host-env interface)
  trains exactly like the pure-JAX scan of ``foda_jax.runner.loop``.
"""
from __future__ import annotations

import os

import jax
import numpy as np
import pandas as pd
import pytest

from foda_jax.config import Config, hyper_for
from foda_jax.envs import make, wrapper
from foda_jax.runner import host_loop, loop
from foda_jax.runner.options import RunOptions
from foda_jax.runner.spec import RunSpec, stack_hypers

SMALL = dict(hidden=(16, 16), batch_size=16, buffer_size=1000, fast_size=100)


def _options(chunk_steps: int, eval_every: int, **kw) -> RunOptions:
    """The run options of this file's runs: one eval episode, no progress bar unless asked."""
    return RunOptions(chunk_steps=chunk_steps, eval_every=eval_every, eval_episodes=1, **{"progress": False, **kw})


def _spec(cfg: Config, methods, seeds):
    labels = [{"method": m, "seed": s} for m in methods for s in seeds]
    keys = jax.vmap(jax.random.PRNGKey)(np.array([lab["seed"] for lab in labels]))
    return RunSpec(cfg, labels, stack_hypers([hyper_for(lab["method"]) for lab in labels]), keys)


def test_metaworld_reach_steps_with_success():
    """HostVecEnv('reach') through HostRuns: Transition arrays, success flags, truncation."""
    pytest.importorskip("metaworld")
    from foda_jax.envs.metaworld_env import HostVecEnv

    runs = host_loop.HostRuns([HostVecEnv("reach", 2, 0, episode_length=10)])
    obs = runs.reset()
    assert obs.shape == (1, 2, 39) and obs.dtype == np.float32
    rng = np.random.default_rng(0)
    for i in range(10):
        _, trans, running_t = runs.step(rng.uniform(-1, 1, (1, 2, 4)))
        assert trans.obs.shape == (1, 2, 39) and trans.action.shape == (1, 2, 4)
        assert trans.t.dtype == np.int32 and trans.truncated.dtype == np.bool_
        np.testing.assert_array_equal(trans.t, i)
    assert trans.truncated.all() and not trans.terminated.any()
    np.testing.assert_array_equal(running_t, 0)  # auto-reset after the time limit
    stats = runs.pop_stats()
    assert stats["episodes"][0] == 2 and 0.0 <= stats["train_success"][0] <= 1.0
    assert np.isfinite(stats["train_return"][0])
    _, raw = runs.envs[0].step(np.zeros((2, 4)))
    assert host_loop._success(raw, 2).dtype == bool
    runs.envs[0].close()


def test_host_loop_trains_metaworld(tmp_path):
    """2 foda runs (seeds 0, 1; one HostVecEnv each) learn for 40 updates: finite losses, success logged."""
    pytest.importorskip("metaworld")
    from foda_jax.envs.metaworld_env import HostVecEnv

    cfg = Config(env="reach", method="foda", total_steps=60, num_envs=2, warmup_steps=20, **SMALL)
    spec = _spec(cfg, ["foda"], [0, 1])
    mk = lambda off: lambda r, lab, n, L: HostVecEnv("reach", n, lab["seed"] + off, episode_length=15)  # noqa: E731
    out = host_loop.run(spec, str(tmp_path), _options(20, 40), log=lambda *_: None,
                        env_factory=mk(0), eval_env_factory=mk(99))
    df = pd.read_csv(tmp_path / "metrics.csv")
    assert list(df["env_steps"]) == [20, 20, 40, 40, 60, 60]
    late = df[df["env_steps"] > 20]
    for c in ("critic_loss", "actor_loss", "disc_loss", "v_loss"):
        assert np.isfinite(late[c]).all() and (late[c] != 0).all(), c
    ev = df[np.isfinite(df["eval_return"].astype(float))]
    assert list(ev["env_steps"]) == [40, 40, 60, 60]
    assert ev["eval_success"].between(0, 1).all() and df["train_success"].dropna().between(0, 1).all()
    assert df["episodes"].sum() == 2 * 2 * 30 // 15  # 2 runs x 2 envs x 30 steps, 15 per episode
    assert len(out["final_eval"]) == 2 and int(np.asarray(out["state"].step)[0]) == 30
    assert not np.allclose(df["train_return"].iloc[0], df["train_return"].iloc[1])  # distinct envs per run
    timing = pd.read_csv(tmp_path / "timing.csv")  # one row per chunk, as the scan loop writes it
    assert list(timing.env_steps) == [20, 40, 60] and (timing.chunk_s > 0).all()
    assert (timing.eval_s[1:] > 0).all() and out["steady_env_steps_per_s"] > 0


class JaxHostEnv:
    """A jittable env behind HostVecEnv's interface, with the scan's initial env state.

    Its first reset reproduces ``train.init_state``'s env (key split index 5),
    so the host loop and the scan see identical episodes.
    """

    def __init__(self, spec, num_envs: int, run_key):
        self.num_envs = num_envs
        self.state = wrapper.batch_reset(spec, jax.random.split(run_key, 7)[5], num_envs)
        self._step = jax.jit(lambda s, a: wrapper.batch_step(spec, s, a))

    @property
    def t(self):
        return np.asarray(self.state.t)

    def reset(self):
        return np.asarray(self.state.obs)

    def step(self, actions):
        self.state, tr = self._step(self.state, jax.numpy.asarray(actions))
        return np.asarray(self.state.obs), {k: np.asarray(v) for k, v in vars(tr).items()}


@pytest.mark.parametrize("method", ["sac", "foda-lr"])
def test_host_loop_matches_scan(tmp_path, capsys, method):
    """pendulum via the host loop == the scan loop (same keys, same env episodes; foda-lr with
    refreshes of its prefix log-ratio every 50 iterations after warm-up); the host loop
    shows a progress bar with one rate and the time left, and exports the policy at its evaluation."""
    cfg = Config(env="pendulum", method=method, total_steps=300, warmup_steps=100, lr_refresh_steps=50, **SMALL)
    spec = _spec(cfg, [method], [3])
    penv = make("pendulum")
    a = loop.run(spec, str(tmp_path / "scan"), _options(100, 10**9), log=lambda *_: None)
    b = host_loop.run(spec, str(tmp_path / "host"), _options(100, 10**9, progress=True), log=lambda *_: None,
                      env_factory=lambda r, lab, n, L: JaxHostEnv(penv, n, spec.keys[r]),
                      eval_env_factory=lambda r, lab, n, L: JaxHostEnv(penv, n, spec.keys[r]))
    bar = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert "300/300 env steps per run" in bar and bar.count("env-steps/s") == 1 and "left" in bar
    assert sorted(os.listdir(tmp_path / "host" / "policies" / f"{method}_seed3")) == ["300", "best.json"]
    da, db = (pd.read_csv(os.path.join(tmp_path, d, "metrics.csv")) for d in ("scan", "host"))
    extra = ("lr_L_absmean",) if method != "sac" else ()
    for c in ("critic_loss", "actor_loss", "alpha", "q_mean", "reward") + extra:
        np.testing.assert_allclose(db[c], da[c], rtol=1e-4, atol=1e-6, err_msg=c)
    if method != "sac":
        assert da["lr_L_absmean"].iloc[-1] > 0
    for x, y in zip(jax.tree_util.tree_leaves(a["state"].actor.params), jax.tree_util.tree_leaves(b["state"].actor.params)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)


def test_worker_processes_train_exactly_like_one_process(tmp_path):
    """MetaWorld reach, one run of 4 envs: stepped in 3 worker processes (its envs cut over all
    three) == stepped in this process, bit for bit."""
    pytest.importorskip("metaworld")
    cfg = Config(env="reach", method="sac", total_steps=80, num_envs=4, warmup_steps=40, **SMALL)
    spec = _spec(cfg, ["sac"], [0])
    quiet = dict(log=lambda *_: None)  # one (final) evaluation
    a = host_loop.run(spec, str(tmp_path / "local"), _options(40, 10**9, workers=0), **quiet)
    b = host_loop.run(spec, str(tmp_path / "workers"), _options(40, 10**9, workers=3), **quiet)
    da, db = (pd.read_csv(tmp_path / d / "metrics.csv") for d in ("local", "workers"))
    pd.testing.assert_frame_equal(da, db)
    assert np.isfinite(da["eval_return"].iloc[-1:]).all()  # the evaluation ran (a full 500-step episode)
    for x, y in zip(jax.tree_util.tree_leaves(a["state"]), jax.tree_util.tree_leaves(b["state"])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_two_halves_train_like_one_program(tmp_path):
    """MetaWorld reach, 3 runs of 2 envs in 2 worker processes: the runs in two halves that take
    turns with the learner (1 run, then 2) train like all 3 stepped in this process, to float
    rounding (the learner's vmap is over fewer runs); counts and steps are equal."""
    pytest.importorskip("metaworld")
    cfg = Config(env="reach", method="sac", total_steps=80, num_envs=2, warmup_steps=40, **SMALL)
    spec = _spec(cfg, ["sac"], [0, 1, 2])
    logged = []
    a = host_loop.run(spec, str(tmp_path / "one"), _options(40, 10**9, workers=0), log=lambda *_: None)
    b = host_loop.run(spec, str(tmp_path / "halves"), _options(40, 10**9, workers=2), log=logged.append)
    assert any("in two halves that take turns with the learner" in str(x) for x in logged), logged
    da, db = (pd.read_csv(tmp_path / d / "metrics.csv") for d in ("one", "halves"))
    assert list(da.columns) == list(db.columns) and len(da) == len(db) == 6
    for c in da.columns:
        if da[c].dtype.kind not in "fc":
            np.testing.assert_array_equal(db[c], da[c], err_msg=c)
        else:
            np.testing.assert_allclose(db[c], da[c], rtol=1e-4, atol=1e-6, err_msg=c)
    for x, y in zip(jax.tree_util.tree_leaves(a["state"]), jax.tree_util.tree_leaves(b["state"])):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype.kind == "f":
            np.testing.assert_allclose(y, x, rtol=1e-4, atol=1e-6)
        else:
            np.testing.assert_array_equal(y, x)
    # each run keeps its own seed in halves: the three runs' actors differ
    kernel = np.asarray(max(jax.tree_util.tree_leaves(b["state"].actor.params), key=lambda x: x.ndim))
    assert not np.allclose(kernel[0], kernel[1]) and not np.allclose(kernel[1], kernel[2])


def test_worker_envs_step_like_local_envs_across_episode_ends():
    """WorkerEnvs (2 processes, 3 envs) == LocalEnvs over 505 random steps, through a reset at 500."""
    pytest.importorskip("metaworld")
    from foda_jax.envs.metaworld_env import HostVecEnv
    from foda_jax.runner.workers import LocalEnvs, WorkerEnvs

    recipes = [(HostVecEnv, ("reach", 1, seed)) for seed in (0, 1, 2)]
    local, workers = LocalEnvs([c(*a) for c, a in recipes]), WorkerEnvs(recipes, workers=2)
    try:
        for x, y in zip(local.reset(), workers.reset()):
            np.testing.assert_array_equal(x, y)
        rng = np.random.default_rng(0)
        for _ in range(505):
            acts = [rng.uniform(-1, 1, (1, 4)).astype(np.float32) for _ in recipes]
            for (o1, tr1, t1), (o2, tr2, t2) in zip(local.step(acts), workers.step(acts)):
                np.testing.assert_array_equal(o1, o2), np.testing.assert_array_equal(t1, t2)
                for k in ("reward", "next_obs", "terminated", "truncated", "ret", "s0"):
                    np.testing.assert_array_equal(tr1[k], tr2[k], err_msg=k)
        assert all(int(t[0]) == 6 for _, _, t in workers.step(acts))  # every env restarted after step 500
    finally:
        local.close(), workers.close()


def test_pieced_envs_step_like_whole_envs_across_episode_ends():
    """Two runs of 3 envs cut over 3 workers (HostVecEnv(first=...)) == the whole HostVecEnvs,
    over 25 random steps through two resets of a 10-step episode."""
    pytest.importorskip("metaworld")
    from foda_jax.envs.metaworld_env import HostVecEnv
    from foda_jax.runner.workers import PiecedEnvs, WorkerEnvs, balanced_pieces

    pieces = balanced_pieces([3, 3], 3)
    assert pieces == [(0, 0, 2, 0), (0, 2, 3, 1), (1, 0, 1, 1), (1, 1, 3, 2)]
    whole = [HostVecEnv("reach", 3, seed, episode_length=10) for seed in (0, 1)]
    recipes = [(HostVecEnv, ("reach", b - a, g, 10, None, a)) for g, a, b, _ in pieces]
    pieced = PiecedEnvs(WorkerEnvs(recipes, 3, assign=[w for *_, w in pieces]), [g for g, *_ in pieces])
    try:
        assert pieced.num_envs == [3, 3]
        for x, e in zip(pieced.reset(), whole):
            np.testing.assert_array_equal(x, e.reset())
        rng = np.random.default_rng(0)
        for _ in range(25):
            acts = [rng.uniform(-1, 1, (3, 4)).astype(np.float32) for _ in whole]
            for (o, tr, t), e, a in zip(pieced.step(acts), whole, acts):
                o2, tr2 = e.step(a)
                np.testing.assert_array_equal(o, o2), np.testing.assert_array_equal(t, e.t)
                for k in ("reward", "next_obs", "terminated", "truncated", "ret", "s0", "t"):
                    np.testing.assert_array_equal(tr[k], tr2[k], err_msg=k)
                np.testing.assert_array_equal(tr["info"]["success"], tr2["info"]["success"])
    finally:
        pieced.close()
        for e in whole:
            e.close()


def test_balanced_pieces_give_every_worker_its_share():
    """20 runs of 80 envs over 16 workers: 100 envs each, a run in at most two pieces."""
    from foda_jax.runner.workers import balanced_pieces

    pieces = balanced_pieces([80] * 20, 16)
    per_worker = np.bincount([w for *_, w in pieces], weights=[b - a for _, a, b, _ in pieces])
    assert per_worker.tolist() == [100.0] * 16 and len(pieces) == 32
    for g in range(20):
        mine = [(a, b) for h, a, b, _ in pieces if h == g]
        assert mine[0][0] == 0 and mine[-1][1] == 80 and len(mine) <= 2
        assert all(x[1] == y[0] for x, y in zip(mine, mine[1:]))  # contiguous
    assert balanced_pieces([5, 1, 7], 40)[-1][3] == 12  # never more workers than envs
    with pytest.raises(ValueError, match="workers >= 1"):
        balanced_pieces([3], 0)


def _broken_env(message):
    raise ValueError(message)


def test_a_worker_error_comes_back_with_its_message():
    """An env that fails to build in a worker raises RuntimeError naming the worker and the error."""
    from foda_jax.runner.workers import WorkerEnvs

    with pytest.raises(RuntimeError, match=r"host worker 0 \(envs \[0\]\): ValueError: no such task"):
        WorkerEnvs([(_broken_env, ("no such task",))], workers=1)


def test_cli_trains_metaworld_with_worker_processes(tmp_path):
    """``python -m foda_jax.train --env=reach --host-workers=2``: exits 0, says so (the runs in two
    halves), writes its logs; ``--resume --steps`` continues it from its checkpoint in halves."""
    pytest.importorskip("metaworld")
    import subprocess
    import sys

    run_dir = tmp_path / "run"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-m", "foda_jax.train", "--env=reach", "--method=sac", "--num-seeds=2",
                           "--num-envs=2", "--hidden=16,16", "--batch-size=16", "--buffer-size=1000",
                           "--steps=40", "--warmup=20", "--chunk-steps=20", "--eval-episodes=1", "--host-workers=2",
                           "--no-progress", "--run-dir", str(run_dir)],
                          cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "2 run(s) stepped in 2 worker process(es), in two halves that take turns with the learner" in proc.stdout
    assert len(pd.read_csv(run_dir / "metrics.csv")) == 4 and (run_dir / "timing.csv").exists()
    proc = subprocess.run([sys.executable, "-m", "foda_jax.train", "--resume", str(run_dir), "--steps=60"],
                          cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "resuming 2 run(s) at env step 40 of 60" in proc.stdout and "two halves" in proc.stdout, proc.stdout
    df = pd.read_csv(run_dir / "metrics.csv")
    assert sorted(df["env_steps"].unique()) == [20, 40, 60] and np.isfinite(df["critic_loss"].iloc[-2:]).all()
