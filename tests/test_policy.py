"""Trained policies: load_policy, policy-only exports, foda_jax.evaluate, HTML pages and videos.

One tiny pendulum program (SAC and FoDA, one seed each; the shapes of
tests/test_checkpoint.py's runs, so the compile cache serves both) is
trained by the CLI; its actors are loaded by index, by name and by label,
compared with the checkpoint's state, evaluated against the run's own final
evaluation. Brax (inverted_pendulum) and Playground (cartpole-balance)
policies are exports of freshly initialised actors: their tests exercise
loading, evaluation and drawing, not learning.
"""
from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import cli, evaluate, networks, render, train
from foda_jax._version import package_version
from foda_jax.agent import build
from foda_jax.config import Config, ConfigError
from foda_jax.policy import load_policy
from foda_jax.runner.report import names
from foda_jax.runner.rundir import checkpoint, policy_export

STEPS = 400
FLAGS = ["--env", "pendulum", "--method", "sac,foda", "--num-seeds", "1", "--hidden", "16,16",
         "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
         "--chunk-steps", "100", "--eval-every", "200", "--checkpoint-every", "200",
         "--eval-episodes", "2", "--keep", "3", "--keep-policies", "1", "--no-progress", "--steps", str(STEPS)]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished two-run program (sac_seed0, foda_seed0): checkpoints at 200 and 400,
    evaluations (and policy exports, the newest one kept besides the best) at 200 and 400."""
    d = tmp_path_factory.mktemp("policy") / "run"
    assert cli.main(FLAGS + ["--run-dir", str(d)]) == 0
    return d


def export_of_fresh_actor(run_dir, env: str, obs_dim: int, act_dim: int, seed: int = 0) -> Config:
    """Write a policy export (env step 0) of a freshly initialised actor for ``env``; returns its Config."""
    cfg = Config(env=env, hidden=(16, 16))
    params = networks.Actor(cfg.hidden, act_dim).init(jax.random.PRNGKey(seed), jnp.zeros((1, obs_dim)))
    stacked = jax.tree_util.tree_map(lambda a: a[None], params)
    policy_export.write(str(run_dir), cfg, [{"method": "sac", "seed": seed}], stacked, 0, None)
    return cfg


# --- run names ---------------------------------------------------------------
def test_run_names_and_selection():
    labels = [{"method": "sac", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0},
              {"method": "foda", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0},
              {"method": "foda", "seed": 0, "eta0": 7.5, "lfiw_temp": 5.0},
              {"method": "lfiw", "seed": 3, "eta0": 10.0, "lfiw_temp": 2.5}]
    run_names = names.run_names(labels)
    assert run_names == ["sac_seed0", "foda_eta0-10_seed0", "foda_eta0-7.5_seed0", "lfiw_seed3"]
    assert [names.select_run(labels, n) for n in run_names] == [0, 1, 2, 3]
    assert names.select_run(labels, "foda_eta0-7.5") == 2
    assert names.select_run(labels, {"method": "lfiw"}) == 3
    assert names.select_run(labels, "2") == 2
    with pytest.raises(names.RunChoiceError, match="matches 2 runs"):
        names.select_run(labels, "foda_seed0")
    with pytest.raises(names.RunChoiceError, match="no run matches"):
        names.select_run(labels, "sac_seed1")
    with pytest.raises(names.RunChoiceError, match="cannot read 'fast'"):
        names.select_run(labels, "fast_seed0")
    with pytest.raises(names.RunChoiceError, match="out of range"):
        names.select_run(labels, 4)
    with pytest.raises(names.RunChoiceError, match="has 4 runs"):
        names.select_run(labels, None)
    assert names.select_run(labels[:1], None) == 0
    # a repeated label still gets a unique name
    assert names.run_names(labels[:1] * 2) == ["sac_seed0_run0", "sac_seed0_run1"]


# --- load_policy from checkpoints ------------------------------------------------
def test_run_names_of_hyphenated_methods():
    """foda-c and foda-v keep their hyphen; a partial name with a hyphenated method selects."""
    labels = [{"method": "foda", "seed": 0, "eta0": 5.0, "lfiw_temp": 5.0},
              {"method": "foda-c", "seed": 0, "eta0": 10.0, "lfiw_temp": 5.0},
              {"method": "foda-v", "seed": 0, "eta0": 10.0, "lfiw_temp": 2.5},
              {"method": "foda-lr", "seed": 1, "eta0": 5.0, "lfiw_temp": 5.0}]
    assert names.run_names(labels) == ["foda_seed0", "foda-c_seed0", "foda-v_seed0", "foda-lr_seed1"]
    assert names.parse_name("foda-c_eta0-10_seed0") == {"method": "foda-c", "eta0": 10.0, "seed": 0}
    assert [names.select_run(labels, n) for n in ("foda-c", "foda-v_seed0", "foda-lr_seed1", "foda")] == [1, 2, 3, 0]


def test_load_by_index_name_and_label(run_dir):
    by_index = load_policy(run_dir, run=1)
    by_name = load_policy(run_dir, run="foda_seed0")
    by_part = load_policy(run_dir, run="foda")
    by_old = load_policy(run_dir, run="foda-eta0_10-seed0")  # a name of the earlier scheme
    by_label = load_policy(run_dir, run={"method": "foda", "seed": 0})
    assert by_index.name == "foda_seed0" and by_index.env_step == STEPS
    assert by_index.source == "checkpoint" and (by_index.obs_dim, by_index.act_dim) == (3, 1)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    want = np.asarray(by_index(obs))
    assert want.shape == (5, 1) and np.all(np.abs(want) <= 1.0)
    for pi in (by_name, by_part, by_old, by_label):
        np.testing.assert_array_equal(np.asarray(pi(obs)), want)
    assert np.asarray(by_index(obs[0])).shape == (1,)
    sac = load_policy(run_dir, run="sac_seed0")
    assert sac.run == 0 and not np.array_equal(np.asarray(sac(obs)), want)
    assert repr(by_index) == (f"Policy(pendulum, foda, run 'foda_seed0', env step {STEPS}, from checkpoint; "
                              "obs [3] -> action [1], mean action)")


def test_each_run_is_described_as_itself(run_dir):
    """sac and foda in one program: each run's policy (checkpoint or export), policy.json,
    run_info.json and TensorBoard config state its own method, learners and eta0."""
    own = {"sac_seed0": ("sac", frozenset(), None), "foda_seed0": ("foda", frozenset({"disc", "value"}), 10.0)}
    for name, (method, learners, eta0) in own.items():
        for source in ("checkpoint", "export"):
            pi = load_policy(run_dir, run=name, source=source)
            assert (pi.name, pi.cfg.method, pi.cfg.active_learners) == (name, method, learners), source
            assert pi.record["method"] == method and pi.record["learners"] == sorted(learners)
            assert pi.record.get("eta0") == eta0 and pi.record["seed"] == 0 and pi.record["hidden"] == [16, 16]
        step = policy_export.steps(str(run_dir), name)[-1]
        meta = json.loads((run_dir / "policies" / name / str(step) / "policy.json").read_text())
        assert meta["config"]["method"] == method and meta["config"]["learners"] == sorted(learners)
        assert meta["record"] == load_policy(run_dir, run=name, source="export").record
    info = json.loads((run_dir / "run_info.json").read_text())
    assert info["config"]["method"] == "sac" and info["config"]["learners"] == ["disc", "value"]  # the program's
    assert [(r["name"], r["method"], r["learners"], r.get("eta0")) for r in info["runs"]] == [
        (n, m, sorted(lr), e) for n, (m, lr, e) in own.items()]
    assert info["foda_jax"] == package_version() and info["git_dirty"] in (True, False, None)
    assert info["git_commit"] and info["devices"] and "jax" in info["packages"]
    pytest.importorskip("tensorboardX")
    assert sorted(os.listdir(run_dir / "tb")) == sorted(own)
    for rec in info["runs"]:
        assert tensorboard_config(run_dir / "tb" / rec["name"]) == rec


def tensorboard_config(run_tb_dir) -> dict:
    """The run record a run's TensorBoard events hold as text (tag ``config``)."""
    import glob
    import struct

    from tensorboardX.proto import event_pb2

    texts = []
    for path in glob.glob(os.path.join(run_tb_dir, "events.out.tfevents.*")):
        with open(path, "rb") as f:
            while len(head := f.read(12)) == 12:
                event = event_pb2.Event.FromString(f.read(struct.unpack("<Q", head[:8])[0]))
                f.read(4)
                texts += [v.tensor.string_val[0].decode() for v in event.summary.value
                          if v.tag == "config/text_summary"]
    (text,) = texts
    return json.loads(text.strip("`\n"))


def test_an_export_under_the_earlier_names_loads(run_dir, tmp_path):
    """policies/ written by the earlier scheme (``foda-eta0_10-seed0/``, named so in runs.json) load
    by old and new names alike."""
    import shutil

    d = tmp_path / "old"
    shutil.copytree(run_dir / "policies", d / "policies")
    old = {"sac_seed0": "sac-seed0", "foda_seed0": "foda-eta0_10-seed0"}
    for new, was in old.items():
        os.rename(d / "policies" / new, d / "policies" / was)
    runs = json.loads((d / "policies" / "runs.json").read_text())
    (d / "policies" / "runs.json").write_text(json.dumps({**runs, "names": list(old.values())}))
    for new, was in old.items():
        a, b = load_policy(d, run=was), load_policy(d, run=new)
        assert a.name == b.name == new and a.env_step == b.env_step == STEPS and a.cfg == b.cfg
        assert a.cfg.method == new.split("_")[0]


def test_actor_is_the_checkpoints(run_dir):
    """The actor read alone equals the actor of the fully loaded checkpoint, at each step."""
    for step in (200, 400):
        full = checkpoint.load(str(run_dir), step=step).state.actor.params
        for r in (0, 1):
            pi = load_policy(run_dir, run=r, step=step)
            assert pi.env_step == step
            for a, b in zip(jax.tree_util.tree_leaves(pi.params), jax.tree_util.tree_leaves(full)):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[r])


def test_a_damaged_actor_checksum_is_refused(run_dir, tmp_path):
    """The actor read alone is checked against the checkpoint's CRC32s (here: a recorded one altered,
    and the metadata's own SHA-256 recomputed so that only the leaf's CRC disagrees)."""
    import shutil

    from foda_jax.runner.rundir import integrity

    d = tmp_path / "copy"
    shutil.copytree(run_dir, d)
    path = d / "checkpoints" / "400" / "meta" / "metadata"
    meta = json.loads(path.read_text())
    leaf = next(k for k in meta["checksums"] if k.startswith(".actor.params"))
    meta["checksums"][leaf] ^= 1
    path.write_text(json.dumps(integrity.seal(meta)))
    with pytest.raises(checkpoint.CheckpointError, match=r"checkpoint 400 .* is corrupt: \.actor\.params.* fails"):
        load_policy(d, run=0, source="checkpoint")
    assert load_policy(d, run=0, step=200).env_step == 200  # the earlier checkpoint still loads


def test_sampling_policy(run_dir):
    pi = load_policy(run_dir, run=1, deterministic=False)
    mean = load_policy(run_dir, run=1)
    obs = np.zeros((64, 3), np.float32)
    a1, a2 = np.asarray(pi(obs, jax.random.PRNGKey(1))), np.asarray(pi(obs, jax.random.PRNGKey(2)))
    assert a1.shape == (64, 1) and np.all(np.abs(a1) <= 1.0)
    assert not np.array_equal(a1, a2)  # fresh noise per key
    np.testing.assert_array_equal(a1, np.asarray(pi(obs, jax.random.PRNGKey(1))))
    assert abs(float(a1.mean()) - float(np.asarray(mean(obs)).mean())) < 0.5
    with pytest.raises(ValueError, match="needs a PRNG key"):
        pi(obs)
    with pytest.raises(ValueError, match="takes no key"):
        mean(obs, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"obs must be \[3\]"):
        mean(np.zeros((2, 4)))


def test_missing_inputs_are_one_line_config_errors(run_dir, tmp_path):
    cases = [(dict(run_dir=tmp_path / "nope"), "does not exist"),
             (dict(run_dir=tmp_path), "neither a checkpoint"),
             (dict(run_dir=run_dir, run="foda_seed7"), "no run matches"),
             (dict(run_dir=run_dir, run=None), "has 2 runs"),
             (dict(run_dir=run_dir, run=0, step=300), r"no checkpoint at env step 300 \(it has 200, 400\), "
                                                      r"and run sac_seed0 .* has no policy export at env step 300"),
             (dict(run_dir=run_dir, run=0, step=300, source="export"), "no policy export at env step 300"),
             (dict(run_dir=run_dir, run=0, step="best", source="checkpoint"), "'best' names a policy export"),
             (dict(run_dir=run_dir, run=0, source="disk"), "source must be one of")]
    for kw, msg in cases:
        with pytest.raises(ConfigError, match=msg) as e:
            load_policy(**kw)
        assert "\n" not in str(e.value)


# --- evaluation ---------------------------------------------------------------
def test_evaluation_equals_the_runs_final_eval(run_dir):
    """With the driver's key (run key, fold_in 12345, fold_in the iteration), the episodes and
    their mean are the run's own final evaluation (summary.json)."""
    with open(run_dir / "summary.json") as f:
        final = json.load(f)["final_eval"]
    meta = checkpoint.peek(str(run_dir))
    keys = checkpoint.keys_from_list(meta["keys"])
    cfg, episodes = checkpoint.config_from_dict(meta["config"]), meta["options"]["eval_episodes"]
    ag = build(cfg)
    for r in (0, 1):
        pi = load_policy(run_dir, run=r)
        key = jax.random.fold_in(jax.random.fold_in(keys[r], 12345), STEPS // cfg.num_envs)
        returns = evaluate.episode_returns(pi, evaluate.task_spec(pi.cfg), key, episodes)
        assert returns.shape == (episodes,) and np.all(np.isfinite(returns))
        np.testing.assert_allclose(returns.mean(), final[r], rtol=1e-5)
        np.testing.assert_allclose(returns.mean(), train.make_eval(ag, episodes)(pi.params, key),
                                   rtol=1e-6)


def test_evaluate_cli(run_dir, tmp_path, capsys):
    out = tmp_path / "eval.json"
    argv = [str(run_dir), "--episodes", "3", "--seed", "5", "--json", str(out), "--compile-cache", "off"]
    assert evaluate.main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == ["sac_seed0", "foda_seed0"]
    res = json.loads(out.read_text())
    assert [r["run"] for r in res] == ["sac_seed0", "foda_seed0"]
    for r in res:
        assert len(r["returns"]) == 3 and np.isfinite(r["mean"]) and r["seed"] == 5
        np.testing.assert_allclose(r["mean"], np.mean(r["returns"]), rtol=1e-6)
        np.testing.assert_allclose(r["std"], np.std(r["returns"]), rtol=1e-5, atol=1e-6)
    # the same seed gives the same episodes; another seed other ones
    assert evaluate.main([str(run_dir), "--run", "foda_seed0", "--episodes", "3", "--seed", "5",
                          "--json", str(out)]) == 0
    again = json.loads(out.read_text())
    assert again[0]["returns"] == res[1]["returns"]
    assert evaluate.main([str(run_dir), "--run", "1", "--episodes", "3", "--seed", "6", "--json", str(out),
                          "--step", "200"]) == 0
    other = json.loads(out.read_text())[0]
    assert other["env_step"] == 200 and other["returns"] != res[1]["returns"]


@pytest.mark.parametrize("argv, msg", [
    (["{missing}"], "does not exist"),
    (["{run}", "--run", "foda_seed7"], "no run matches 'foda_seed7'"),
    (["{run}", "--run", "0", "--step", "300"], "no checkpoint at env step 300"),
    (["{run}", "--step", "soon"], "--step must be an env step or 'best'"),
    (["{run}", "--episodes", "0"], "--eval-episodes must be positive"),
    (["{run}", "--run", "0", "--html", "x.html"], "--html draws Brax tasks"),
    (["{run}", "--html", "x.html"], "--html / --video draw one run"),
])
def test_evaluate_cli_bad_input_exits_2(run_dir, tmp_path, capsys, argv, msg):
    argv = [a.format(missing=tmp_path / "missing", run=run_dir) for a in argv]
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0]


# --- policy-only exports ---------------------------------------------------------
def test_exports_keep_newest_and_best(tmp_path):
    labels = [{"method": "sac", "seed": 0}, {"method": "foda", "seed": 0, "eta0": 10.0}]
    cfg = Config(env="pendulum", hidden=(16, 16))
    actor = networks.Actor(cfg.hidden, 1)
    params = {s: jax.vmap(lambda k: actor.init(k, jnp.zeros((1, 3))))(jax.random.split(jax.random.PRNGKey(s), 2))
              for s in (100, 200, 300, 400, 500)}
    evals = {100: [1.0, 5.0], 200: [9.0, 1.0], 300: [2.0, float("nan")], 400: [3.0, 2.0], 500: [4.0, 3.0]}
    d = tmp_path / "exports"
    for s in sorted(params):
        policy_export.write(str(d), cfg, labels, params[s], s, evals[s], keep=2)
    assert policy_export.steps(str(d), "sac_seed0") == [200, 400, 500]  # newest 2 + the best
    assert policy_export.steps(str(d), "foda_seed0") == [100, 400, 500]
    assert policy_export.best(str(d), "sac_seed0") == {"env_step": 200, "eval_return": 9.0}
    best = load_policy(d, run="sac_seed0", step="best")
    assert best.source == "export" and best.env_step == 200 and best.eval_return == 9.0
    want = jax.tree_util.tree_map(lambda a: np.asarray(a)[0], params[200])
    for a, b in zip(jax.tree_util.tree_leaves(best.params), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(a), b)
    newest = load_policy(d, run=1)  # no checkpoint: the newest export
    assert newest.env_step == 500 and newest.name == "foda_seed0"
    size = sum(os.path.getsize(os.path.join(root, f)) for root, _, fs in os.walk(d / "policies" / "sac_seed0" / "500")
               for f in fs)
    assert size < 50_000
    # a damaged export is refused by its checksum
    npz = d / "policies" / "sac_seed0" / "500" / "actor.npz"
    npz.write_bytes(npz.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(policy_export.PolicyError, match="fails its checksum"):
        load_policy(d, run=0)
    with pytest.raises(policy_export.PolicyError, match="no policy export at env step 300; it has 200, 400, 500"):
        load_policy(d, run=0, step=300)


def test_exports_after_a_resume_point_are_moved_and_the_best_repointed(tmp_path):
    """discard_after(step 200): exports at 300 and 400 move to dest/policies/<name>/ (kept,
    not deleted); a best at 300 is repointed to the best export left (200 over 100)."""
    labels = [{"method": "sac", "seed": 0}]
    cfg = Config(env="pendulum", hidden=(16, 16))
    actor = networks.Actor(cfg.hidden, 1)
    d, dest = str(tmp_path / "run"), str(tmp_path / "run" / "discarded" / "x")
    for s, ret in ((100, 1.0), (200, 2.0), (300, 9.0), (400, 3.0)):
        params = jax.vmap(lambda k: actor.init(k, jnp.zeros((1, 3))))(jax.random.split(jax.random.PRNGKey(s), 1))
        policy_export.write(d, cfg, labels, params, s, [ret], keep=10)
    assert policy_export.best(d, "sac_seed0")["env_step"] == 300
    assert policy_export.discard_after(d, 200, dest) == ["sac_seed0/300", "sac_seed0/400"]
    assert policy_export.steps(d, "sac_seed0") == [100, 200]
    assert policy_export.best(d, "sac_seed0") == {"env_step": 200, "eval_return": 2.0}
    assert sorted(os.listdir(os.path.join(dest, "policies", "sac_seed0"))) == ["300", "400"]
    assert policy_export.discard_after(d, 200, dest) == []  # nothing newer is left
    assert policy_export.discard_after(d, 50, dest) == ["sac_seed0/100", "sac_seed0/200"]
    assert policy_export.best(d, "sac_seed0") is None  # no export left to be the best


def test_resume_step_moves_the_later_exports_aside(run_dir, tmp_path):
    """--resume-step 200 of a finished run: the exports at 400 go to discarded/ with the
    checkpoint at 400, and the resumed run exports 400 again."""
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(run_dir, d)
    assert cli.main(["--resume", str(d), "--resume-step", "200", "--no-progress"]) == 0
    (stamp,) = os.listdir(d / "discarded")
    for name in ("sac_seed0", "foda_seed0"):
        assert os.listdir(d / "discarded" / stamp / "policies" / name) == ["400"]
        assert 400 in policy_export.steps(str(d), name)  # written again by the resumed training
    assert "400" in os.listdir(d / "discarded" / stamp)  # the checkpoint


def test_the_loop_exports_at_each_evaluation(run_dir):
    """--keep-policies 1: each run keeps its newest export and its best by eval return."""
    import pandas as pd

    metrics = pd.read_csv(run_dir / "metrics.csv")
    evals = metrics[metrics["eval_return"].notna()]
    for r, name in enumerate(["sac_seed0", "foda_seed0"]):
        ret = evals[evals["run"] == r].set_index("env_steps")["eval_return"]
        assert list(ret.index) == [200, 400]
        best = int(ret.idxmax())
        assert policy_export.best(str(run_dir), name) == {"env_step": best, "eval_return": pytest.approx(ret[best])}
        assert policy_export.steps(str(run_dir), name) == sorted({best, 400})
        exported = load_policy(run_dir, run=name, source="export")
        assert exported.env_step == 400 and exported.eval_return == pytest.approx(ret[400])
        from_ckpt = load_policy(run_dir, run=name)
        for a, b in zip(jax.tree_util.tree_leaves(exported.params), jax.tree_util.tree_leaves(from_ckpt.params)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert load_policy(run_dir, run=name, step="best").env_step == best


def test_export_of_a_trained_run_acts_like_its_checkpoint(run_dir, tmp_path):
    r = checkpoint.load(str(run_dir))
    d = tmp_path / "copy"
    policy_export.write(str(d), r.run_spec.cfg, r.run_spec.labels, r.state.actor.params, r.step, [0.0, 1.0])
    obs = np.random.default_rng(1).normal(size=(7, 3)).astype(np.float32)
    for run in ("sac_seed0", "foda_seed0"):
        np.testing.assert_array_equal(np.asarray(load_policy(d, run=run)(obs)),
                                      np.asarray(load_policy(run_dir, run=run)(obs)))


# --- other task families ---------------------------------------------------------
def test_playground_policy_round_trip(tmp_path):
    """cartpole-balance: an export loads, acts on the task's observations and evaluates reproducibly."""
    pytest.importorskip("mujoco_playground")
    spec = evaluate.task_spec(Config(env="cartpole-balance"))
    export_of_fresh_actor(tmp_path, "cartpole-balance", spec.obs_dim, spec.act_dim)
    pi = load_policy(tmp_path)
    assert pi.cfg.env == "cartpole-balance" and pi.act_dim == spec.act_dim == 1
    first = evaluate.evaluate(pi, episodes=2, seed=0, spec=spec)
    second = evaluate.evaluate(pi, episodes=2, seed=0, spec=spec)
    assert first["returns"] == second["returns"] and np.all(np.isfinite(first["returns"]))
    assert 0.0 < first["mean"] <= spec.episode_length  # DM Control rewards are in [0, 1] per step


@pytest.fixture(scope="module")
def brax_dir(tmp_path_factory):
    """An export-only run directory of a fresh actor on Brax's inverted_pendulum."""
    pytest.importorskip("brax")
    d = tmp_path_factory.mktemp("brax")
    export_of_fresh_actor(d, "inverted_pendulum", 4, 1)
    return d


def test_brax_html_page(brax_dir, tmp_path):
    pi = load_policy(brax_dir)
    out = tmp_path / "episode.html"
    steps = render.write_html(pi, evaluate.task_spec(pi.cfg), str(out), jax.random.PRNGKey(0))
    page = out.read_text()
    assert "<html" in page.lower()
    system = json.loads(zlib.decompress(base64.b64decode(re.search(r'var system = "([^"]+)"', page).group(1))))
    assert {"geoms", "states", "link_names"} <= set(system)
    assert len(system["states"]["x"]) == steps + 1  # the reset state and every step
    assert 1 <= steps < 1000  # a random actor drops the pole before the time limit


def _no_gl_env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in [os.getcwd(), env.get("PYTHONPATH")] if p)
    return env


def test_video_without_gl_names_mujoco_gl(brax_dir, tmp_path, monkeypatch, capsys):
    for k in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(k, raising=False)
    assert evaluate.main([str(brax_dir), "--video", str(tmp_path / "out.mp4")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "MUJOCO_GL" in err[0] and "OpenGL" in err[0]
    assert not (tmp_path / "out.mp4").exists()


def test_video_with_egl(brax_dir, tmp_path):
    """Where MUJOCO_GL=egl gives a context (also on some CPU machines), a GIF is written."""
    env = dict(_no_gl_env(), MUJOCO_GL="egl")
    probe = subprocess.run([sys.executable, "-c", render.GL_PROBE], env=env, capture_output=True)
    if probe.returncode != 0:
        pytest.skip("MUJOCO_GL=egl gives no OpenGL context here")
    out = tmp_path / "episode.gif"
    proc = subprocess.run([sys.executable, "-m", "foda_jax.evaluate", str(brax_dir), "--episodes", "1",
                           "--video", str(out)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    import imageio.v2 as imageio

    frames = imageio.mimread(out)
    assert len(frames) >= 2 and frames[0].shape == (240, 240, 3)
    assert frames[0].max() > 0  # not a black picture
