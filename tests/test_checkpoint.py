"""Trustworthy runs: checkpoints, resume, the NaN guard (docs/runs.md).

Every run here uses ONE tiny configuration (``BASE``), so the chunk is
compiled once and later runs (in this process or in a CLI subprocess) hit
the persistent compilation cache that conftest.py sets up.

* A run of N steps resumed to 2N, and a CLI run killed with SIGKILL and
  resumed, give a metrics.csv and a final state bit-identical to an
  uninterrupted run (CPU).
* A truncated or random-bytes checkpoint is refused (exit 2, one line,
  nothing in the run directory changes) and the previous one still loads.
* An injected NaN stops the run (exit 3) naming the loss and env step; no
  bad state is saved.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest

from foda_jax import cli
from foda_jax.runner.rundir import checkpoint, runinfo

STEPS = 800  # a multiple of --eval-every and --checkpoint-every, as is STEPS // 2
BASE = ["--env", "pendulum", "--method", "foda", "--num-seeds", "2", "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--chunk-steps", "100", "--eval-every", "200", "--checkpoint-every", "200",
        "--eval-episodes", "2", "--keep", "3", "--no-progress"]


def train(run_dir, *extra) -> int:
    """The CLI in this process on the BASE config."""
    return cli.main(BASE + ["--run-dir", str(run_dir), *extra])


def tree_snapshot(root) -> dict:
    """relative path -> sha256 of every file (and None for every directory) under root."""
    out = {}
    for d, dirs, files in os.walk(root):
        for name in dirs:
            out[os.path.relpath(os.path.join(d, name), root)] = None
        for name in files:
            p = os.path.join(d, name)
            with open(p, "rb") as f:
                out[os.path.relpath(p, root)] = hashlib.sha256(f.read()).hexdigest()
    return out


def assert_same_state(a, b):
    """Every leaf of two states is bit-identical (same tree paths, NaNs equal)."""
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        assert np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True), jax.tree_util.keystr(path)


def read(path) -> bytes:
    """The bytes of a file."""
    with open(path, "rb") as f:
        return f.read()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted STEPS-step run: its directory."""
    d = tmp_path_factory.mktemp("ref") / "run"
    assert train(d, "--steps", str(STEPS)) == 0
    return d


def test_layout_keep_and_run_info(reference):
    steps = sorted(int(n) for n in os.listdir(reference / "checkpoints") if n.isdigit())
    assert steps == [400, 600, 800]  # every 200 env steps, the newest 3 kept
    r = checkpoint.load(reference)
    assert r.step == STEPS and r.meta["format"] == checkpoint.FORMAT
    assert r.meta["metrics"]["rows"] == 2 * STEPS // 100  # 2 runs x 10 chunks
    assert [lab["seed"] for lab in r.run_spec.labels] == [0, 1] and r.run_spec.cfg.hidden == (16, 16)
    assert int(np.asarray(r.state.step)[0]) == STEPS and r.state.replay.data.obs.shape == (2, 1000, 3)
    info = json.loads(read(reference / runinfo.FILENAME))
    for k in ("config", "labels", "packages", "devices", "git_commit", "argv", "time"):
        assert k in info, k
    assert {"jax", "jaxlib", "flax", "optax", "orbax-checkpoint"} <= set(info["packages"])
    assert info["config"]["hidden"] == [16, 16] and info["resumes"] == []
    timing = pd.read_csv(reference / "timing.csv")  # one row per chunk; saves where checkpoints were written
    assert list(timing.env_steps) == list(range(100, STEPS + 1, 100)) and (timing.chunk_s > 0).all()
    assert list(timing.env_steps[timing.save_s > 0]) == list(range(200, STEPS + 1, 200))
    summary = json.loads(read(reference / "summary.json"))
    assert summary["steady_env_steps_per_s"] > 0 and summary["env_steps_per_s"] > 0


def test_extend_then_resume_equals_uninterrupted(reference, tmp_path):
    d = tmp_path / "run"
    assert train(d, "--steps", str(STEPS // 2)) == 0
    # same seed and config, run twice: the first half is the reference's first half
    half = read(d / "metrics.csv")
    assert read(reference / "metrics.csv").startswith(half)
    # --train-metrics may change on resume (with one update per iteration it changes nothing)
    assert cli.main(["--resume", str(d), "--steps", str(STEPS), "--train-metrics", "last", "--no-progress"]) == 0
    assert read(d / "metrics.csv") == read(reference / "metrics.csv")
    assert_same_state(checkpoint.load(d).state, checkpoint.load(reference).state)
    info = json.loads(read(d / runinfo.FILENAME))
    assert [e["from_env_step"] for e in info["resumes"]] == [STEPS // 2]
    assert checkpoint.peek(d)["layout"]["train_metrics"] == "last"
    assert info["layout"]["train_metrics"] == "mean" and info["resumes"][0]["layout"]["train_metrics"] == "last"


def _wait_and_kill(proc, ckdir, timeout=240.0) -> bool:
    """SIGKILL ``proc`` once a checkpoint exists, preferably while another is being written.

    Returns whether the kill landed mid-save (an orbax tmp directory existed).
    """
    t0, first = time.time(), None
    while time.time() - t0 < timeout:
        assert proc.poll() is None, "the run finished (or failed) before it could be killed"
        names = os.listdir(ckdir) if os.path.isdir(ckdir) else []
        done = [n for n in names if n.isdigit()]
        tmp = [n for n in names if "tmp" in n]
        if done and first is None:
            first = time.time()
        if done and (tmp or len(done) >= 2 or time.time() - first > 0.5):
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            return bool(tmp)
        time.sleep(0.005)
    proc.kill()
    raise AssertionError("no checkpoint appeared in time")


def test_sigkill_then_resume_equals_uninterrupted(reference, tmp_path):
    # The killed run is asked for 2 * STEPS (room to be killed early even on a loaded machine)
    # and resumed to STEPS: total_steps is not part of the program, so this must equal the
    # uninterrupted STEPS-step reference.
    d = tmp_path / "run"
    cmd = [sys.executable, "-m", "foda_jax.train", *BASE, "--steps", str(2 * STEPS), "--run-dir", str(d)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    mid_save = _wait_and_kill(proc, d / "checkpoints")
    print(f"killed {'mid-save' if mid_save else 'between saves'}")
    assert proc.returncode == -signal.SIGKILL
    killed_at = checkpoint.load(d).step
    assert 0 < killed_at < STEPS
    assert cli.main(["--resume", str(d), "--steps", str(STEPS), "--no-progress"]) == 0
    assert read(d / "metrics.csv") == read(reference / "metrics.csv")
    assert_same_state(checkpoint.load(d).state, checkpoint.load(reference).state)
    assert not [n for n in os.listdir(d / "checkpoints") if "tmp" in n]  # cleaned on resume


def test_unfinished_save_is_not_a_checkpoint(reference, tmp_path):
    d = tmp_path / "run"
    shutil.copytree(reference, d)
    junk = d / "checkpoints" / "1200.orbax-checkpoint-tmp-1234567"  # what a kill mid-save leaves
    (junk / "state").mkdir(parents=True)
    (junk / "state" / "half").write_bytes(b"\0" * 10)
    assert checkpoint.load(d).step == STEPS


# orbax's failed read leaves a tensorstore callback that fires on its closed asyncio loop (harmless)
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
@pytest.mark.parametrize("damage", ["truncate", "random"])
def test_corrupt_latest_is_refused_previous_loads(reference, tmp_path, capsys, damage):
    d = tmp_path / "run"
    shutil.copytree(reference, d)
    state_dir = d / "checkpoints" / str(STEPS) / "state"
    files = sorted((p for p in state_dir.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    victim = files[-1]  # the biggest file: the replay buffer's data
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2] if damage == "truncate" else os.urandom(len(data)))
    before = tree_snapshot(d)
    capsys.readouterr()
    assert cli.main(["--resume", str(d), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "corrupt" in err[0], err
    assert "--resume-step 600" in err[0]
    assert tree_snapshot(d) == before  # a refused resume changes nothing
    prev = checkpoint.load(d, step=600)
    assert_same_state(prev.state, checkpoint.load(reference, step=600).state)
    if damage == "truncate":  # the documented fallback: continue from the previous checkpoint
        assert cli.main(["--resume", str(d), "--resume-step", "600", "--no-progress"]) == 0
        assert read(d / "metrics.csv") == read(reference / "metrics.csv")
        assert os.listdir(d / checkpoint.DISCARDED)  # the corrupt one was moved, not deleted
        assert_same_state(checkpoint.load(d).state, checkpoint.load(reference).state)


def test_injected_nan_stops_and_keeps_last_good(tmp_path, capsys):
    d = tmp_path / "run"
    capsys.readouterr()
    assert train(d, "--steps", str(STEPS), "--debug-nan-at-step", "500") == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "non-finite critic_loss" in err[0] and "at env step 501" in err[0], err
    assert "last good checkpoint: env step 400" in err[0], err
    r = checkpoint.load(d)
    assert r.step == 400  # the bad state (step 600) was not saved
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(r.state.critic.params))
    assert np.isfinite(np.asarray(r.state.replay.data.reward)).all()


def test_memory_estimate_refuses_huge_obs():
    from foda_jax.config import Config, ConfigError
    from foda_jax.envs.base import EnvSpec
    from foda_jax.runner.memory import check_memory

    huge = EnvSpec("huge", 100_000, 1, 10, reset=None, step=None)  # 1.2 MB per transition
    with pytest.raises(ConfigError, match=r"replay buffers need .* lower --buffer-size"):
        check_memory(Config(buffer_size=1_000_000, fast_size=10), 4, huge)
    assert check_memory(Config(buffer_size=1000, fast_size=10), 1, huge) > 0


def test_config_of_a_removed_field_loads_only_at_the_value_that_ran_as_now():
    from foda_jax.runner.rundir.runinfo import config_dict
    from foda_jax.config import Config

    saved = {**config_dict(Config()), "update_unroll": 1, "sample_ahead": False}
    assert checkpoint.config_from_dict(saved) == Config()
    for merged in (True, False):  # merged forwards: the same gradients either way
        assert checkpoint.config_from_dict({**saved, "merge_rows": merged}) == Config()
    with pytest.raises(checkpoint.CheckpointError, match="holds update_unroll=4, a setting this foda_jax no longer has"):
        checkpoint.config_from_dict({**saved, "update_unroll": 4})
    with pytest.raises(checkpoint.CheckpointError, match="fields this foda_jax does not know: no_such_field"):
        checkpoint.config_from_dict({**saved, "no_such_field": 1})


def test_zero_size_leaf_survives_save_and_resume(tmp_path, monkeypatch):
    # MJX Data of a model without actuator state holds a zero-size ``act``
    # array (every Playground DMC task); orbax refuses to write those.
    from foda_jax.envs import builtin, registry

    def with_empty_leaf():
        base = builtin.pendulum()

        def reset(key):
            inner, obs = base.reset(key)
            return (inner, jnp.zeros((0, 3), jnp.float32)), obs

        def step(state, action):
            inner, obs, reward, terminated = base.step(state[0], action)
            return (inner, state[1]), obs, reward, terminated

        return dataclasses.replace(base, name="pendulum-empty", reset=reset, step=step)

    monkeypatch.setitem(registry.BUILTIN, "pendulum-empty", with_empty_leaf)
    d = tmp_path / "run"
    flags = [f if f != "pendulum" else "pendulum-empty" for f in BASE]
    assert cli.main(flags + ["--run-dir", str(d), "--steps", "400"]) == 0
    r = checkpoint.load(d)
    assert r.step == 400 and r.state.env.inner[1].shape == (2, 1, 0, 3)
    assert cli.main(["--resume", str(d), "--steps", "600", "--no-progress"]) == 0
    assert checkpoint.load(d).step == 600


def test_resume_check_tool(tmp_path):
    # experiments.diagnostics.resume_check: straight vs half + --resume, compared leaf by leaf
    from experiments.diagnostics import resume_check

    flags = [f for f in BASE if f != "--no-progress"] + ["--steps", "400"]
    assert resume_check.main(["--out", str(tmp_path), "--"] + flags) == 0
    rep = json.loads(read(tmp_path / "resume_check.json"))
    assert rep["identical_final_state"] and rep["metrics"]["first_step"] == 300
    assert all(v["rel_max"] == 0 for v in rep["metrics"]["columns"].values())
    # and it does see a difference when there is one
    st = checkpoint.load(tmp_path / "straight").state
    bumped = st.replace(critic=st.critic.replace(params=jax.tree_util.tree_map(lambda x: x + 1e-3,
                                                                                st.critic.params)))
    d = resume_check.leaf_diffs(st, bumped)
    assert not d[".critic.params"]["identical"] and abs(d[".critic.params"]["max_abs"] - 1e-3) < 1e-4
    assert d[".actor.params"]["identical"] and d[".actor.params"]["max_abs"] == 0


def test_memory_estimate_counts_the_run_groups_copy_on_a_gpu(monkeypatch):
    """On a GPU the buffers count once, twice with run groups (a chunk holds the groups' slices
    beside the state); on the CPU twice either way (the state and a save's host copy)."""
    import jax

    from foda_jax.config import Config, ConfigError
    from foda_jax.envs.base import EnvSpec
    from foda_jax.runner import memory

    spec = EnvSpec("small", 10, 1, 10, reset=None, step=None)
    cfg = Config(buffer_size=1000, fast_size=10)
    cpu = memory.check_memory(cfg, 2, spec)
    assert memory.check_memory(cfg, 2, spec, grouped=True) == cpu
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    have = cpu * 3 // 4  # room for the buffers once, not twice
    monkeypatch.setattr(memory, "available", lambda on_cpu: (have, "the GPU"))
    assert memory.check_memory(cfg, 2, spec) == cpu // 2
    with pytest.raises(ConfigError, match=r"x 2 \(the state and its run groups' copy\)"):
        memory.check_memory(cfg, 2, spec, grouped=True)
