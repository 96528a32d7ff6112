"""Task names: ours and the simulators' own spellings, the unknown-name message, MetaWorld coverage.

* Every MuJoCo Playground DM Control name and every MetaWorld name resolves to
  our name (the one configs, run directories and tables store), through the
  registry, ``--env``, compare's ``--tasks`` and the reference-score lookup.
* An unknown name gets one line: close matches, then what exists by family.
* Every MT1 task of the installed metaworld builds, resets and steps once.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from foda_jax import cli, compare, envs, flags
from foda_jax.analysis import references
from foda_jax.envs import registry, sim_names
from foda_jax.envs.registry import UnknownEnvError


def test_every_playground_name_resolves_to_ours():
    """CheetahRun -> cheetah-run, ... for all of DMC_TO_PLAYGROUND, both ways."""
    for ours, playground in sim_names.DMC_TO_PLAYGROUND.items():
        assert registry.canonical(playground) == ours == registry.canonical(ours)
        assert registry.family_of(playground) == "playground"
    assert registry.canonical("CheetahRun") == "cheetah-run"


def test_names_are_unambiguous():
    """No spelling is both ours and an alias; every alias points at one of our names."""
    ours, alias = registry.valid_names(), registry.aliases()
    assert len(ours) == len(set(ours))
    assert not set(ours) & set(alias)
    assert set(alias.values()) <= set(ours)


def test_playground_name_builds_the_same_spec():
    """envs.make('CartpoleBalance') is the spec of 'cartpole-balance', named as ours."""
    pytest.importorskip("mujoco_playground")
    spec = envs.make("CartpoleBalance")
    assert spec.name == "cartpole-balance" and spec.family == "playground"
    assert (spec.obs_dim, spec.act_dim, spec.episode_length) == (5, 1, 1000)


def test_metaworld_names_cover_mt1():
    """Our MetaWorld names are MT1's env names of the installed package without '-v3'."""
    metaworld = pytest.importorskip("metaworld")
    tasks = sim_names.metaworld_tasks()
    assert [t + "-v3" for t in tasks] == list(metaworld.MT1.ENV_NAMES)
    assert {"stick-push", "pick-place", "basketball", "peg-insert-side", "sweep", "hammer", "reach"} <= set(tasks)
    for task in tasks:
        assert registry.canonical(task + "-v3") == task == registry.canonical(task)
        assert registry.family_of(task + "-v3") == "host" and flags.is_host_task(task + "-v3")
    spec = envs.make("reach-v3")
    assert (spec.name, spec.family, spec.obs_dim, spec.act_dim) == ("reach", "host", 39, 4)


def test_listing_names_builds_no_model():
    """valid_names / an unknown-name message import neither Brax nor Playground nor build a MuJoCo model."""
    code = ("import sys, mujoco\n"
            "def refuse(*a, **k): raise AssertionError('a MuJoCo model was built')\n"
            "for name in ('from_xml_path', 'from_xml_string', 'from_binary_path'):\n"
            "    setattr(mujoco.MjModel, name, staticmethod(refuse))\n"
            "from foda_jax.envs import registry\n"
            "names = registry.valid_names(); registry.unknown_message('nope')\n"
            "assert 'reach' in names and 'cheetah-run' in names, names\n"
            "assert not {'brax', 'mujoco_playground'} & set(sys.modules), 'a simulator was imported'\n")
    pytest.importorskip("mujoco")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_unknown_name_message():
    """One line: the close match, every family, MetaWorld's count, the docs page."""
    with pytest.raises(UnknownEnvError) as e:
        envs.make("cheeta-run")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("unknown env 'cheeta-run'; did you mean cheetah-run? ")
    for part in ("built-in: pendulum, pointmass", "Brax: ant, halfcheetah", "DM Control: acrobot-swingup",
                 "docs/environments.md"):
        assert part in msg, part
    tasks = sim_names.metaworld_tasks()
    assert (f"MetaWorld: {len(tasks)} tasks" if tasks else "MetaWorld: not installed") in msg
    with pytest.raises(UnknownEnvError, match="did you mean CheetahRun"):
        registry.canonical("CheetaRun")
    assert "did you mean" not in registry.unknown_message("zzzzzzzz")


def test_cli_unknown_env_exits_2_with_one_line(capsys):
    assert cli.main(["--env=cheeta-run"]) == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and line.startswith("error: unknown env 'cheeta-run'; did you mean cheetah-run?")


def test_flags_store_our_spelling():
    """--env and compare's --tasks take either spelling and hold ours; the Config stores ours."""
    assert cli.parser().parse_args(["--env", "WalkerRun"]).env == "walker-run"
    assert cli.parser().parse_args(["--env", "nope"]).env == "nope"  # refused later, with the message
    args = compare.parser().parse_args(["--tasks", "CheetahRun,pendulum,hopper-hop"])
    assert args.tasks == ["cheetah-run", "pendulum", "hopper-hop"]
    assert cli.config_from_args(cli.parser().parse_args(["--env", "pointmass"])).env == "pointmass"
    if sim_names.metaworld_tasks():
        args = cli.parser().parse_args(["--env", "pick-place-v3"])
        assert args.env == "pick-place" and cli.config_from_args(args).env == "pick-place"


def test_compare_refuses_an_unknown_task(capsys):
    assert compare.main(["--tasks", "pendulum,cheeta-run", "--steps", "10"]) == 2
    err = capsys.readouterr().err
    assert "--tasks: unknown env 'cheeta-run'; did you mean cheetah-run?" in err


def test_reference_lookup_takes_either_spelling(tmp_path):
    """reference_for / load_refs key on our names whatever spelling they are given."""
    assert references.reference_for("CheetahRun", "eval_return") == references.reference_for("cheetah-run", "eval_return")
    path = tmp_path / "refs.json"
    path.write_text(json.dumps({"WalkerRun": [1.0, 2.0], "my-task": [0.0, 5.0]}))
    refs = references.load_refs(str(path))
    assert set(refs) == {"walker-run", "my-task"}
    assert references.reference_for("WalkerRun", "eval_return", refs)[:2] == (1.0, 2.0)


@pytest.fixture
def two_goals(monkeypatch):
    """MT1 pre-samples 2 goals instead of 50 (metaworld's own ``_N_GOALS``, its ``num_goals`` option):
    a goal costs ~100 physics steps to sample, the goals' number changes nothing checked here."""
    metaworld = pytest.importorskip("metaworld")
    monkeypatch.setattr(metaworld, "_N_GOALS", 2)


@pytest.mark.parametrize("task", sim_names.metaworld_tasks() or ["(metaworld not installed)"])
def test_every_metaworld_task_resets_and_steps(task, two_goals):
    """HostVecEnv(task): 39-d obs, one random step with a finite reward and a bool success flag."""
    from foda_jax.envs.metaworld_env import HostVecEnv

    env = HostVecEnv(task, 1, seed=0, episode_length=10)
    try:
        obs = env.reset()
        assert obs.shape == (1, 39) and obs.dtype == np.float32 and np.isfinite(obs).all()
        obs, tr = env.step(np.random.default_rng(0).uniform(-1, 1, (1, env.act_dim)))
        assert env.act_dim == 4 and obs.shape == tr["next_obs"].shape == (1, 39)
        assert np.isfinite(tr["reward"]).all() and np.isfinite(tr["next_obs"]).all()
        assert tr["info"]["success"].dtype == bool and tr["info"]["success"].shape == (1,)
        assert not tr["terminated"].any() and not tr["truncated"].any() and int(env.t[0]) == 1
    finally:
        env.close()


def test_cli_trains_a_metaworld_task_under_its_own_name(tmp_path, monkeypatch, capsys):
    """``--env door-open-v3`` (not one of the paper's tasks): trains, and the default run directory,
    run_info.json and metrics.csv say ``door-open``."""
    pytest.importorskip("metaworld")
    import pandas as pd

    monkeypatch.chdir(tmp_path)
    rc = cli.main(["--env=door-open-v3", "--method=sac", "--num-envs=1", "--hidden=16,16", "--batch-size=16",
                   "--buffer-size=1000", "--steps=40", "--warmup=20", "--chunk-steps=20", "--eval-episodes=1",
                   "--host-workers=0", "--no-progress"])
    assert rc == 0, capsys.readouterr().err[-2000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.startswith("door-open-sac-")
    assert json.loads((run_dir / "run_info.json").read_text())["config"]["env"] == "door-open"
    df = pd.read_csv(run_dir / "metrics.csv")
    assert list(df["env_steps"]) == [20, 40] and df["eval_success"].iloc[-1] in (0.0, 1.0)
