"""A run directory reads as one run, however it was made (foda_jax.analysis.rundirs, foda_jax.hostdirs).

One tiny pendulum program, SAC x 2 seeds, is trained by the CLI in this
process (a plain ``foda-train`` run directory), then 4 seeds of it by two
processes launched with ``JAX_NUM_PROCESSES=2`` (a multi-host run:
``host0-of-2/`` holds seeds 0 and 1, ``host1-of-2/`` seeds 2 and 3). Each host
runs a program of the plain run's shape, so the compile cache serves all three
and host 0 logs the plain run's metrics.csv byte for byte. ``foda-plot``,
``foda-agreement``, ``foda-evaluate`` and ``load_policy`` then read both
directories; the host folders' own checks (a host missing, launches mixed)
and the naming of a multi-host sweep use folders written without training.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import cli, evaluate, hostdirs, networks, policy
from foda_jax.analysis import agreement, plot
from foda_jax.config import Config
from foda_jax.runner.rundir import policy_export

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FLAGS = ["--env", "pendulum", "--method", "sac", "--hidden", "16,16", "--batch-size", "16",
         "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100", "--chunk-steps", "100",
         "--eval-every", "200", "--checkpoint-every", "200", "--eval-episodes", "2", "--no-progress",
         "--steps", "400"]


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """(plain run directory of seeds 0-1, multi-host run directory of seeds 0-3 over 2 hosts)."""
    root = tmp_path_factory.mktemp("rundirs")
    single, multi = root / "single", root / "multi"
    assert cli.main(FLAGS + ["--num-seeds", "2", "--run-dir", str(single)]) == 0
    argv = [sys.executable, "-m", "foda_jax.train", *FLAGS, "--num-seeds", "4", "--run-dir", str(multi)]
    procs = [subprocess.Popen(argv, cwd=ROOT, env={**os.environ, "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(i)},
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    return single, multi


def final_evals(run_dir) -> list:
    """The final eval return of each run, from the run's summary.json."""
    with open(os.path.join(run_dir, "summary.json")) as f:
        return json.load(f)["final_eval"]


def final_cell(path) -> str:
    """The sac cell of the pendulum row of a final_scores.md."""
    with open(path) as f:
        row = next(line for line in f if line.startswith("| pendulum |"))
    return row.split("|")[3].strip()


def test_a_train_run_dir_plots_as_one_task(dirs, capsys):
    single, _ = dirs
    df = plot.load_runs(str(single))
    assert set(df["task"]) == {"pendulum"} and set(df["variant"]) == {"sac"} and "run" not in df
    assert sorted(df.groupby("seed")["env_steps"].apply(list).items()) == [(0, [100, 200, 300, 400]),
                                                                             (1, [100, 200, 300, 400])]
    assert plot.main([str(single), "--reps", "20"]) == 0
    assert f"wrote {single / 'iqm.md'}" in capsys.readouterr().out
    want = final_evals(single)
    assert final_cell(single / "final_scores.md") == f"{np.mean(want):.0f} ± {np.std(want):.0f} (2)"


def test_each_host_writes_a_whole_run_dir_of_its_slice(dirs):
    single, multi = dirs
    assert hostdirs.host_dirs(str(multi)) == [str(multi / "host0-of-2"), str(multi / "host1-of-2")]
    assert hostdirs.host_dirs(str(single)) == []
    assert (multi / "host0-of-2" / "metrics.csv").read_bytes() == (single / "metrics.csv").read_bytes()


def test_a_multi_host_run_reads_as_one_run(dirs, capsys, tmp_path):
    _, multi = dirs
    assert [lab["seed"] for lab in policy.run_labels(str(multi))] == [0, 1, 2, 3]
    pi = policy.load_policy(str(multi), run="sac_seed3")
    assert (pi.run, pi.name, pi.record["name"], pi.label["seed"]) == (3, "sac_seed3", "sac_seed3", 3)
    own = policy.load_policy(str(multi / "host1-of-2"), run=1)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(pi.params),
                                                    jax.tree_util.tree_leaves(own.params)))
    out = tmp_path / "eval.json"
    assert evaluate.main([str(multi), "--episodes", "2", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == [f"sac_seed{k}" for k in range(4)]
    assert evaluate.main([str(multi / "host1-of-2"), "--run", "1", "--episodes", "2"]) == 0
    assert capsys.readouterr().out.strip().split("return")[1] == lines[3].split("return")[1]  # the same episodes
    finals = final_evals(multi / "host0-of-2") + final_evals(multi / "host1-of-2")
    df = plot.load_runs(str(multi))
    last = df[df["env_steps"] == 400].sort_values("seed")
    assert last["seed"].tolist() == [0, 1, 2, 3] and np.allclose(last["eval_return"], finals)
    assert plot.main([str(multi), "--reps", "20"]) == 0
    assert final_cell(multi / "final_scores.md") == f"{np.mean(finals):.0f} ± {np.std(finals):.0f} (4)"


def test_agreement_of_a_run_dir_and_a_multi_host_run(dirs, capsys):
    single, multi = dirs
    assert agreement.main([str(single), str(multi), "--reps", "20"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| pendulum |"))
    a, b = final_evals(single), final_evals(multi / "host0-of-2") + final_evals(multi / "host1-of-2")
    assert row.split("|")[2:5] == [" sac ", " 400 ", f" {np.mean(a):.1f} ± {np.std(a):.1f} (2) "]
    assert row.split("|")[5] == f" {np.mean(b):.1f} ± {np.std(b):.1f} (4) "


@pytest.mark.parametrize("folders, error", [
    (["host0-of-2"], "is a 2-host run without host1-of-2/"),
    (["host0-of-2", "host1-of-2", "host2-of-3"], "launches over 2 and 3 hosts"),
])
def test_host_folders_that_are_not_one_launch_are_refused(tmp_path, capsys, folders, error):
    for name in folders:
        (tmp_path / name).mkdir()
    assert evaluate.main([str(tmp_path)]) == 2
    assert plot.main([str(tmp_path)]) == 2
    for line in capsys.readouterr().err.splitlines():
        assert line.startswith("error: ") and error in line


def test_a_multi_host_sweep_is_named_as_one_program(tmp_path):
    """Host 1's only run is ``foda_seed0`` in its own folder, ``foda_eta0-10_seed0`` in the program."""
    cfg = Config(env="pendulum", hidden=(16, 16))
    params = []
    for host, eta0 in enumerate((5.0, 10.0)):
        p = networks.Actor(cfg.hidden, 1).init(jax.random.PRNGKey(host), jnp.zeros((1, 3)))
        policy_export.write(str(tmp_path / f"host{host}-of-2"), cfg, [{"method": "foda", "seed": 0, "eta0": eta0}],
                            jax.tree_util.tree_map(lambda a: a[None], p), 0)
        params.append(p)
    assert policy.load_policy(str(tmp_path / "host1-of-2")).name == "foda_seed0"
    pi = policy.load_policy(str(tmp_path), run="foda_eta0-10_seed0")
    assert (pi.run, pi.name, pi.record["name"], pi.record["eta0"]) == (1, "foda_eta0-10_seed0", "foda_eta0-10_seed0", 10.0)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(pi.params),
                                                    jax.tree_util.tree_leaves(params[1])))
    assert policy.load_policy(str(tmp_path), run=0).name == "foda_eta0-5_seed0"


def test_a_suite_task_folder_and_a_run_dir_without_its_task(tmp_path, capsys):
    """A suite's task folder reads by its per-run CSVs; a metrics.csv without run_info.json is refused."""
    task = tmp_path / "pendulum"
    task.mkdir()
    for seed in (0, 1):
        (task / f"sac_seed{seed}.csv").write_text(
            f"task,variant,method,seed,env_steps,eval_return\npendulum,sac,sac,{seed},100,{-100.0 * seed}\n")
    (task / "metrics.csv").write_text("run,method,seed,env_steps,eval_return\n0,sac,0,100,1.0\n")
    df = plot.load_runs(str(task))
    assert sorted(df["seed"]) == [0, 1] and df["eval_return"].tolist() == [0.0, -100.0]
    bare = tmp_path / "bare"
    bare.mkdir()
    (bare / "metrics.csv").write_text("run,method,seed,env_steps,eval_return\n0,sac,0,100,1.0\n")
    assert plot.main([str(bare)]) == 2
    assert capsys.readouterr().err == f"error: {bare} has metrics.csv but no run_info.json naming its task\n"
