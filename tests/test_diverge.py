"""One diverged run does not stop the others (docs/runs.md, "The non-finite guard").

A 3-run SAC program on pendulum (tiny nets, 400 env steps) where the NaN test
hook poisons run 1's rewards at env step 200:

* runs 0 and 2 log the same metrics.csv rows and end with the same state, bit
  for bit, as in the program without the poison; run 1 is frozen at its
  learners of env step 200 and recorded as diverged at env step 201
  (metrics.csv, summary.json, one console line); the CLI exits 0;
* every run poisoned: exit 3; ``--stop-on-diverge``: exit 3 at the first;
* a resume keeps the diverged flag (it is state).

Plus the traced rule itself (:func:`foda_jax.train.freeze_diverged`) on
non-finite parameters with finite losses.
"""
from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import cli, train
from foda_jax.agent import build
from foda_jax.config import hyper_for
from foda_jax.runner import diverge
from foda_jax.runner.report import names
from foda_jax.runner.rundir import checkpoint

RUNS = 3
BASE = ["--env", "pendulum", "--method", "sac", "--num-seeds", str(RUNS), "--hidden", "16,16",
        "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
        "--chunk-steps", "100", "--eval-every", "200", "--checkpoint-every", "200", "--eval-episodes", "2",
        "--no-progress"]
POISON = ["--debug-nan-at-step", "200", "--debug-nan-runs", "1"]
AT = 201  # the first update after the hook (env step 200, one env) is that of env step 201


def train_cli(run_dir, *extra) -> int:
    """The CLI in this process on the BASE config (400 env steps unless ``extra`` says otherwise)."""
    return cli.main(BASE + ["--steps", "400", "--run-dir", str(run_dir), *extra])


def rows(run_dir):
    """metrics.csv as a list of dicts of strings."""
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def leaves(tree, run: int):
    """Every leaf of a run-stacked tree at run ``run``, as numpy arrays."""
    return [np.asarray(x)[run] for x in jax.tree_util.tree_leaves(tree)]


def name_of(run_dir, r: int) -> str:
    """Run ``r``'s name (:func:`foda_jax.runner.report.names.run_names`) from ``run_dir``'s summary.json."""
    with open(run_dir / "summary.json") as f:
        return names.run_names(json.load(f)["labels"])[r]


def same(a, b) -> bool:
    """Bit-identical lists of arrays (NaNs equal)."""
    return len(a) == len(b) and all(np.array_equal(x, y, equal_nan=True) for x, y in zip(a, b))


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The program without the poison: its run directory."""
    d = tmp_path_factory.mktemp("clean") / "run"
    assert train_cli(d) == 0
    return d


@pytest.fixture(scope="module")
def poisoned(tmp_path_factory):
    """The program with run 1 poisoned at env step 200: (run directory, printed lines)."""
    d = tmp_path_factory.mktemp("poisoned") / "run"
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert train_cli(d, *POISON) == 0  # the others went on: success
    return d, out.getvalue().splitlines()


def test_the_other_runs_are_bit_identical_to_the_program_without_the_poison(clean, poisoned):
    d, _ = poisoned
    a, b = rows(clean), rows(d)
    assert len(a) == len(b) == RUNS * 4
    others = [(x, y) for x, y in zip(a, b) if x["run"] != "1"]
    assert len(others) == 8 and all(x == y for x, y in others)
    s_clean, s_pois = checkpoint.load(clean).state, checkpoint.load(d).state
    for r in (0, 2):
        assert same(leaves(s_clean, r), leaves(s_pois, r)), r
    # the poisoned run's rows differ from its clean twin's from the poisoned chunk on
    assert [x == y for x, y in zip(a, b) if x["run"] == "1"] == [True, True, False, False]


def test_the_diverged_run_is_frozen_and_recorded(clean, poisoned):
    d, lines = poisoned
    final = checkpoint.load(d).state
    assert diverge.diverged_at(final).tolist() == [-1, AT, -1]
    before = checkpoint.load(clean, step=200).state  # run 1's learners just before its first bad update
    assert same(leaves(train.learners_of(before), 1), leaves(train.learners_of(final), 1))
    assert all(np.isfinite(x).all() for x in leaves(train.learners_of(final), 1))
    assert np.asarray(final.step)[1] == 400  # its env and buffer went on
    got = {(x["run"], x["env_steps"]): x["diverged_at"] for x in rows(d)}
    assert [got["1", s] for s in ("100", "200", "300", "400")] == ["", "", str(AT), str(AT)]
    assert {got["0", "400"], got["2", "400"]} == {""}
    with open(d / "summary.json") as f:
        assert json.load(f)["diverged_at"] == [None, AT, None]
    said = [line for line in lines if "diverged" in line]
    assert said == [f"run 1 ({name_of(d, 1)}) diverged at env step {AT} (non-finite critic_loss); "
                    f"frozen, the other 2 go on"], lines


def test_every_run_diverged_exits_3(tmp_path, capsys):
    assert train_cli(tmp_path / "run", "--debug-nan-at-step", "200") == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: non-finite critic_loss in run 0"), err
    assert f"at env step {AT} (every run has diverged); stopped" in err[0], err
    assert "last good checkpoint: env step 200" in err[0], err
    assert checkpoint.load(tmp_path / "run").step == 200  # the bad chunk was not saved


def test_stop_on_diverge_stops_at_the_first(tmp_path, capsys):
    assert train_cli(tmp_path / "run", *POISON, "--stop-on-diverge") == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("error: non-finite critic_loss in run 1 ({'method': 'sac', 'seed': 1"), err
    assert err[0].endswith(f") at env step {AT}; stopped (last good checkpoint: env step 200)"), err
    assert checkpoint.load(tmp_path / "run").step == 200
    assert rows(tmp_path / "run")[-1]["env_steps"] == "300"  # the bad chunk's rows, for diagnosis


def test_a_resume_keeps_the_diverged_flag(tmp_path, poisoned, capsys):
    d = tmp_path / "run"
    assert train_cli(d, *POISON, "--steps", "300") == 0
    capsys.readouterr()
    # the hook off for the rest: run 1's new rewards are finite, yet it stays frozen
    assert cli.main(["--resume", str(d), "--steps", "400", "--debug-nan-at-step", "-1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert f"note: run 1 ({name_of(d, 1)}) diverged at env step {AT} before this checkpoint; it stays frozen" in out
    ref, _ = poisoned
    # the 300-step run evaluated at its end, the reference did not (docs/runs.md, "Extending a run")
    drop = lambda rs: [{**x, "eval_return": ""} if x["env_steps"] == "300" else x for x in rs]  # noqa: E731
    assert drop(rows(d)) == drop(rows(ref))
    a, b = checkpoint.load(d).state, checkpoint.load(ref).state
    for r in range(RUNS):
        assert same(leaves(a, r), leaves(b, r)), r


def test_non_finite_parameters_alone_freeze_the_run():
    """freeze_diverged: learners gone NaN with finite losses (no ``nonfinite`` bit) freeze the run
    at that iteration's env step, and it stays frozen when later updates are finite again."""
    from conftest import tiny

    cfg = tiny(method="sac", num_envs=2)
    old = train.init_state(build(cfg), jax.random.PRNGKey(0), hyper_for("sac")).replace(step=jnp.asarray(7))
    bump = lambda s, v: s.replace(critic=s.critic.replace(  # noqa: E731
        params=jax.tree_util.tree_map(lambda x: x + v, s.critic.params)))
    assert same(jax.tree_util.tree_leaves(train.freeze_diverged(cfg, old, bump(old, 1.0))),
                jax.tree_util.tree_leaves(bump(old, 1.0).replace(diverged_at=jnp.asarray(-1, jnp.int32))))
    frozen = train.freeze_diverged(cfg, old, bump(old, jnp.nan))
    assert int(frozen.diverged_at) == 16 and int(frozen.nonfinite) == 0
    assert same(jax.tree_util.tree_leaves(frozen.critic), jax.tree_util.tree_leaves(old.critic))
    later = train.freeze_diverged(cfg, frozen.replace(step=jnp.asarray(9)), bump(frozen, 1.0))
    assert int(later.diverged_at) == 16
    assert same(jax.tree_util.tree_leaves(later.critic), jax.tree_util.tree_leaves(old.critic))
