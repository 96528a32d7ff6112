"""foda_jax.compare (``foda-compare``) / plot / sensitivity end to end on the pure-JAX pendulum (tiny sizes).

One shared program runs sac and foda x 2 seeds; it is stopped by --max-minutes
after its first chunk and finished by --resume. Its sac runs must equal a run
of sac alone with the same seeds (to float tolerance), which checks the
method-as-Hyper-point sharing and the resume at once.

The training commands run as subprocesses (the real command lines, exit
codes included) with ``--xla_backend_optimization_level=0`` removed from
XLA_FLAGS: with that flag (tests/conftest.py sets it) XLA's CPU backend makes
the vmapped sac/foda chunk on pendulum go non-finite after ~100 updates, which
the default optimisation level (and ``--xla_llvm_disable_expensive_passes``)
does not; final states are read back from the runs' checkpoints.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pandas as pd
import pytest

from foda_jax import compare, flags, sensitivity
from foda_jax.runner.rundir import taskdir
from foda_jax.analysis import plot

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--suite=builtin", "--num-seeds=2", "--steps=400", "--hidden=16,16", "--batch-size=16",
        "--buffer-size=2000", "--warmup=100", "--chunk-steps=100", "--eval-every=200",
        "--eval-episodes=2", "--checkpoint-every=200", "--no-progress", "--bootstrap-reps=200"]
COMPARED = ["train_return", "critic_loss", "actor_loss", "alpha", "q_mean", "entropy", "eval_return"]


def _env() -> dict:
    """This environment, less the XLA flag that miscompiles the vmapped chunk (see above)."""
    env = dict(os.environ)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_backend_optimization_level")]
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def _cli(argv, module="foda_jax.compare"):
    """Run ``python -m module argv``; returns (exit code, stdout + stderr)."""
    p = subprocess.run([sys.executable, "-m", module, *argv], cwd=ROOT, env=_env(),
                       capture_output=True, text=True, timeout=900)
    return p.returncode, p.stdout + p.stderr


def _final_state(out: str):
    """The run-stacked TrainState saved at the end of ``out``'s pendulum task."""
    from foda_jax.runner.rundir import checkpoint

    return checkpoint.load(os.path.join(out, "pendulum")).state


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """sac,foda x 2 seeds in one program: paused after one chunk, then resumed to the end."""
    out = str(tmp_path_factory.mktemp("compare"))
    argv = TINY + ["--method=sac,foda", f"--run-dir={out}"]
    code_paused, log_paused = _cli(argv + ["--max-minutes=0.0001"])
    with open(os.path.join(out, "pendulum", "metrics.csv")) as f:
        rows_paused = sum(1 for _ in f) - 1
    code_done, log_done = _cli(argv + ["--resume"])
    assert code_done == 0, log_done[-3000:]
    return dict(out=out, paused=code_paused, rows_paused=rows_paused, done=code_done,
                log=log_paused + log_done)


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """sac alone (no auxiliary learners compiled in), same 2 seeds, uninterrupted."""
    out = str(tmp_path_factory.mktemp("alone"))
    code, log = _cli(TINY + ["--method=sac", f"--run-dir={out}", "--no-plots"])
    assert code == 0, log[-3000:]
    return dict(out=out)


def test_pause_and_resume(shared):
    """--max-minutes stops at the first chunk boundary (exit 75); --resume finishes (exit 0)."""
    assert shared["paused"] == compare.EXIT_PAUSED and shared["done"] == 0, shared["log"][-3000:]
    assert "paused (pendulum at env step 100)" in shared["log"] and "resuming at env step 100" in shared["log"]
    assert shared["rows_paused"] == 4  # 4 runs x the first chunk
    df = pd.read_csv(os.path.join(shared["out"], "pendulum", "metrics.csv"))
    assert len(df) == 4 * 4 and not df.duplicated(["run", "env_steps"]).any()
    timing = pd.read_csv(os.path.join(shared["out"], "pendulum", "timing.csv"))
    assert list(timing["env_steps"]) == [100, 200, 300, 400]  # the paused chunk keeps its row
    assert timing["save_s"].iloc[0] > 0  # the pause saved


def test_every_output_written(shared):
    """Per-run CSVs, the combined CSV, the curves, the table and the IQM."""
    out = shared["out"]
    for name in ("all_runs.csv", "learning_curves.png", "final_scores.md", "iqm.md", "iqm.json", "iqm.png",
                 "manifest.json"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    for m in ("sac", "foda"):
        for s in (0, 1):
            df = pd.read_csv(os.path.join(out, "pendulum", f"{m}_seed{s}.csv"))
            assert list(df["env_steps"]) == [100, 200, 300, 400]
            assert {"eval_return", "train_return", "critic_loss", "w_mean"} <= set(df)
            assert np.isfinite(df["eval_return"].iloc[[1, 3]]).all()
            assert (df["method"] == m).all() and (df["seed"] == s).all()
    table = open(os.path.join(out, "final_scores.md")).read()
    assert "| pendulum | 400 |" in table and "sac" in table and "foda" in table and "±" in table
    iqm = json.load(open(os.path.join(out, "iqm.json")))
    assert set(iqm["methods"]) == {"sac", "foda"}
    for v in iqm["methods"].values():
        assert v["ci_low"] <= v["iqm"] <= v["ci_high"] and v["runs"] == 2 and v["tasks"] == 1
    assert len(pd.read_csv(os.path.join(out, "all_runs.csv"))) == 16


def test_provenance_and_one_name_per_run(shared):
    """RESULTS_DIR/run_info.json records each call's versions, devices and commit; the task's
    TensorBoard and policy directories are named as its per-run CSVs."""
    from foda_jax._version import package_version
    from foda_jax.runner.rundir import runinfo

    out = shared["out"]
    with open(os.path.join(out, "run_info.json")) as f:
        info = json.load(f)
    assert "--max-minutes=0.0001" in info["argv"] and "--resume" in info["later_calls"][0]["argv"]
    for call in (info, *info["later_calls"]):
        assert call["foda_jax"] == package_version() and call["devices"] and "jax" in call["packages"]
        assert call["git_commit"] == runinfo.git_commit() and call["git_dirty"] in (True, False, None)
    stems = sorted(f"{m}_seed{s}" for m in ("sac", "foda") for s in (0, 1))
    task = os.path.join(out, "pendulum")
    assert sorted(n[:-4] for n in os.listdir(task) if n.endswith("_seed0.csv") or n.endswith("_seed1.csv")) == stems
    assert sorted(os.listdir(os.path.join(task, "tb"))) == stems
    assert sorted(n for n in os.listdir(os.path.join(task, "policies")) if n != "runs.json") == stems


def test_shared_program_equals_method_alone(shared, alone):
    """sac inside the sac+foda program == sac alone, same seeds (rtol 1e-4).

    Not bit-exact: the programs differ in their run-axis size (4 vs 2) and in
    the learners compiled in, so XLA may order float reductions differently;
    the RNG streams and the sac update itself are identical.
    """
    for s in (0, 1):
        a = pd.read_csv(os.path.join(shared["out"], "pendulum", f"sac_seed{s}.csv"))
        b = pd.read_csv(os.path.join(alone["out"], "pendulum", f"sac_seed{s}.csv"))
        for c in COMPARED:
            np.testing.assert_allclose(a[c], b[c], rtol=1e-4, atol=1e-5, err_msg=c)
    sa, sb = _final_state(shared["out"]), _final_state(alone["out"])
    for x, y in zip(jax.tree_util.tree_leaves((sa.actor.params, sa.critic.params)),
                    jax.tree_util.tree_leaves((sb.actor.params, sb.critic.params))):
        # parameters near zero: an absolute 1e-4 (rounding differences grow over the run)
        np.testing.assert_allclose(np.asarray(x)[:2], np.asarray(y), rtol=1e-4, atol=1e-4)


def test_plot_redraws_from_csvs(shared):
    """foda-plot re-creates the figures and tables from the saved CSVs alone."""
    out = shared["out"]
    before = open(os.path.join(out, "final_scores.md")).read()
    for name in ("learning_curves.png", "final_scores.md", "iqm.md", "iqm.json", "iqm.png", "all_runs.csv"):
        os.remove(os.path.join(out, name))
    assert plot.main([out, "--reps", "200"]) == 0
    assert open(os.path.join(out, "final_scores.md")).read() == before
    assert os.path.getsize(os.path.join(out, "learning_curves.png")) > 0


def test_refuses_to_overwrite_or_change(shared):
    """Rerunning into a results dir needs --resume; --resume with other settings is refused."""
    argv = TINY + ["--method=sac,foda", f"--run-dir={shared['out']}"]
    assert compare.main(argv) == 2
    assert compare.main(argv + ["--resume", "--hidden=8,8"]) == 2
    assert compare.main(argv[:1] + ["--num-seeds=3"] + argv[2:] + ["--resume"]) == 2


def test_a_results_folder_on_a_file_is_refused_in_one_line(tmp_path, capsys):
    """A --run-dir that is a file, or lies under one, is refused before anything runs, in
    foda-train's words (one line, exit 2; the run directory checks are shared)."""
    f = tmp_path / "file"
    f.write_text("")
    for run_dir, says in ((f, "is a file, not a directory"), (f / "sub", "which is a file")):
        assert compare.main(TINY + ["--method=sac", f"--run-dir={run_dir}"]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: --run-dir {run_dir} ") and says in err
        assert len(err.strip().splitlines()) == 1
    assert f.read_text() == ""


def test_a_task_folder_is_a_run_directory_foda_train_resumes(shared, tmp_path):
    """A comparison's task folder is an ordinary run directory: ``foda-train --resume`` continues
    it from its checkpoint (whose metadata, made without a command line, takes the resumable flags)."""
    import shutil

    task = str(tmp_path / "pendulum")
    shutil.copytree(os.path.join(shared["out"], "pendulum"), task, ignore=shutil.ignore_patterns("writer.lock"))
    code, log = _cli(["--resume", task, "--steps=600", "--no-progress"], module="foda_jax.train")
    assert code == 0, log[-3000:]
    assert f"{task}: resuming 4 run(s) at env step 400 of 600" in log
    df = pd.read_csv(os.path.join(task, "metrics.csv"))
    assert sorted(df["env_steps"].unique())[-2:] == [500, 600] and (df["env_steps"] == 600).sum() == 4
    assert pd.read_csv(os.path.join(task, "sac_seed0.csv"))["env_steps"].max() == 600  # the CSVs follow
    with open(os.path.join(task, "summary.json")) as f:
        final = json.load(f)["final_eval"]
    # the suite's --resume sees the extended task as finished, with the extension's results
    code, log = _cli(TINY + ["--method=sac,foda", f"--run-dir={tmp_path}", "--resume", "--no-plots"])
    assert code == 0 and "pendulum: finished earlier, at env step 600; skipped" in log, log[-3000:]
    with open(os.path.join(task, "summary.json")) as f:
        assert json.load(f)["final_eval"] == final
    code, log = _cli(["--resume", task, "--steps=600", "--hidden=8,8"], module="foda_jax.train")
    assert code == 2 and "this checkpoint was not made by the CLI, so --hidden cannot be checked" in log


def test_finished_task_is_skipped(shared, capsys):
    """A finished task is not rerun by --resume (the plots are redrawn)."""
    assert compare.main(TINY + ["--method=sac,foda", f"--run-dir={shared['out']}", "--resume"]) == 0
    assert "finished earlier; skipped" in capsys.readouterr().out
    # --resume RUN_DIR, as foda-train spells it, is the same call
    assert compare.main(TINY + ["--method=sac,foda", "--resume", shared["out"]]) == 0
    assert "finished earlier; skipped" in capsys.readouterr().out
    assert compare.main(TINY + ["--method=sac,foda", "--resume", shared["out"], "--run-dir=elsewhere"]) == 2
    assert "name two folders" in capsys.readouterr().err


def test_sensitivity_grid():
    """The eta0 sweep: foda only, every eta0 x seed a run of one program, its own CSV name."""
    args = sensitivity.parser().parse_args(["--tasks=pendulum", "--eta0=5,15", "--num-seeds=2", "--steps=100",
                                            "--suite=builtin", "--hidden=8"])
    args.method = ["foda"]
    tasks, methods, sweep = compare.resolve(args, sweep_eta0=True)
    cfg = compare.task_config(args, tasks[0], methods)
    spec = flags.grid(args, cfg, methods, variants=True, sweep_eta0=sweep)
    assert [(lab["eta0"], lab["seed"]) for lab in spec.labels] == [(5.0, 0), (5.0, 1), (15.0, 0), (15.0, 1)]
    assert [taskdir.run_stem(lab) for lab in spec.labels][:2] == ["foda_eta0-5_seed0", "foda_eta0-5_seed1"]
    np.testing.assert_allclose(spec.hypers.inv_eta0, [0.2, 0.2, 1 / 15, 1 / 15], rtol=1e-6)
    assert cfg.active_learners == frozenset({"disc", "value"})


@pytest.mark.parametrize("norm, default", [("paper", 10.0), ("code", 7.5)])
def test_ablations_take_the_default_eta0_in_a_sweep(tmp_path, norm, default):
    """--method=foda,foda-c,foda-v --eta0=5,15: foda at 5 and 15, the ablations at the norm's default
    eta0, one program; their CSV stems and the manifest's variants follow."""
    args = compare.parser().parse_args(["--tasks=pendulum", "--method=foda,foda-c,foda-v,sac", "--eta0=5,15",
                                        "--num-seeds=1", "--steps=100", "--hidden=8", f"--foda-norm={norm}",
                                        f"--run-dir={tmp_path}"])
    tasks, methods, sweep = compare.resolve(args)
    cfg = compare.task_config(args, tasks[0], methods)
    spec = flags.grid(args, cfg, methods, variants=True, sweep_eta0=sweep)
    assert [(lab["method"], lab["eta0"]) for lab in spec.labels] == [
        ("foda", 5.0), ("foda", 15.0), ("foda-c", default), ("foda-v", default), ("sac", 5.0)]
    assert [taskdir.run_stem(lab) for lab in spec.labels] == [
        "foda_eta0-5_seed0", "foda_eta0-15_seed0", "foda-c_seed0", "foda-v_seed0", "sac_seed0"]
    np.testing.assert_allclose(spec.hypers.inv_eta0, [1 / 5, 1 / 15, 1 / default, 1 / default, 0.0], rtol=1e-6)
    np.testing.assert_array_equal(spec.hypers.delta_c, [1, 1, 1, 0, 1])
    np.testing.assert_array_equal(spec.hypers.delta_v, [1, 1, 0, 1, 1])
    assert cfg.active_learners == frozenset({"disc", "value"})
    compare.write_manifest(args, tasks, methods, sweep)
    with open(os.path.join(str(tmp_path), "manifest.json")) as f:
        assert json.load(f)["variants"] == ["foda eta0=5", "foda eta0=15", "foda-c", "foda-v", "sac"]


def test_one_eta0_is_every_methods():
    """With one --eta0 value the ablations take it too (and the names carry no eta0)."""
    from foda_jax.runner import spec

    labs = spec.labels(["foda", "foda-c", "foda-v"], [5.0], [5.0], [0], variants=True)
    assert [(lab["eta0"], lab["variant"]) for lab in labs] == [(5.0, "foda"), (5.0, "foda-c"), (5.0, "foda-v")]
    labs = spec.labels(["foda", "foda-c", "foda-v"], [5.0, 15.0], [5.0], [0], foda_norm="code")
    assert [lab["eta0"] for lab in labs] == [5.0, 15.0, 7.5, 7.5]


def test_plot_merges_results_dirs(shared, alone, tmp_path):
    """plot OUT DIR1 DIR2 draws the runs of several results dirs (first copy of a run wins)."""
    out = str(tmp_path)
    assert plot.main([out, shared["out"], alone["out"], "--reps", "50"]) == 0
    df = pd.read_csv(os.path.join(out, "all_runs.csv"))
    assert len(df) == 16 and set(df["variant"]) == {"sac", "foda"}
    assert os.path.getsize(os.path.join(out, "learning_curves.png")) > 0


def test_resume_compares_the_checkpoint_not_task_json(shared, tmp_path, capsys):
    """A task's identity is its checkpoint's metadata, as for foda-train --resume: a task.json
    as an older foda_jax wrote it (a field missing, removed ones present) does not matter and
    is written again; a real change is refused in one line naming the field."""
    import json
    import shutil

    out = str(tmp_path / "old")
    shutil.copytree(shared["out"], out)
    meta = os.path.join(out, "pendulum", "task.json")
    with open(meta) as f:
        identity = json.load(f)
    del identity["config"]["matmul_dtype"]
    identity["config"].update(update_unroll=1, sample_ahead=False, merge_rows=True)
    with open(meta, "w") as f:
        json.dump(identity, f)
    argv = TINY + ["--method=sac,foda", f"--run-dir={out}", "--resume", "--no-plots"]
    assert compare.main(argv) == 0
    assert "finished earlier; skipped" in capsys.readouterr().out
    with open(meta) as f:
        config = json.load(f)["config"]
    assert config["matmul_dtype"] == "float32" and "merge_rows" not in config
    assert compare.main(argv + ["--matmul-dtype=bfloat16"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot change matmul_dtype (saved 'float32', given 'bfloat16')" in err[0], err


def test_a_suite_resume_with_more_steps_extends_its_tasks(alone, tmp_path):
    """``foda-compare --resume --steps=N`` extends a finished task as foda-train --resume does:
    from its last checkpoint, the old summary.json set aside; with fewer steps than it ran it is finished."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(alone["out"], out)
    argv = TINY + ["--method=sac", f"--run-dir={out}", "--resume", "--no-plots"]
    code, log = _cli(argv + ["--steps=600"])
    assert code == 0 and "pendulum: resuming at env step 400" in log and "moved the old summary.json" in log, log[-3000:]
    assert pd.read_csv(out / "pendulum" / "sac_seed1.csv")["env_steps"].max() == 600
    with open(out / "pendulum" / "summary.json") as f:
        assert len(json.load(f)["final_eval"]) == 2
    code, log = _cli(argv + ["--steps=400"])
    assert code == 0 and "pendulum: finished earlier, at env step 600; skipped" in log, log[-3000:]


def test_resume_keeps_the_saved_flat_adam_whatever_the_backend(shared, tmp_path, capsys, monkeypatch):
    """A results dir made on the CPU (per-leaf Adam) resumes on a GPU backend as it was made,
    unless --flat-adam asks for the other layout (refused)."""
    import shutil

    out = str(tmp_path / "cpu_made")
    shutil.copytree(shared["out"], out)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    argv = TINY + ["--method=sac,foda", f"--run-dir={out}", "--resume", "--no-plots"]
    assert compare.main(argv) == 0  # concurrent_kernels: on for the GPU, off in the checkpoint, not compared
    assert "finished earlier; skipped" in capsys.readouterr().out
    assert compare.main(argv + ["--no-concurrent-kernels"]) == 0
    capsys.readouterr()
    assert compare.main(argv + ["--group-runs"]) == 0  # group_runs: off for the GPU, on in the checkpoint
    capsys.readouterr()
    assert compare.main(argv + ["--flat-adam"]) == 2
    cap = capsys.readouterr()
    assert "cannot change flat_adam (--flat-adam; saved False, given True)" in cap.out + cap.err
    assert compare.main(argv + ["--no-group-runs"]) == 2  # a suite keeps its run grouping, as foda-train does
    cap = capsys.readouterr()
    assert "cannot change group_runs (--no-group-runs; saved True, given False)" in cap.out + cap.err


def test_resume_sets_aside_policy_exports_newer_than_the_checkpoint(alone, tmp_path):
    """A task killed after its last export but before its last checkpoint (made here by
    removing the final checkpoint and summary.json of a finished copy): --resume restarts at 200,
    moves the exports at 400 to discarded/, and training exports 400 again."""
    import shutil

    from foda_jax.runner.rundir import policy_export

    out = tmp_path / "copy"
    shutil.copytree(alone["out"], out)
    task = out / "pendulum"
    shutil.rmtree(task / "checkpoints" / "400")
    (task / "summary.json").unlink()
    names = sorted(n for n in os.listdir(task / "policies") if os.path.isdir(task / "policies" / n))
    assert names and all(400 in policy_export.steps(str(task), n) for n in names)
    code, log = _cli(TINY + ["--method=sac", f"--run-dir={out}", "--resume", "--no-plots"])
    assert code == 0 and "resuming at env step 200" in log, log[-3000:]
    (stamp,) = os.listdir(task / "discarded")
    for name in names:
        assert os.listdir(task / "discarded" / stamp / "policies" / name) == ["400"], name
        assert 400 in policy_export.steps(str(task), name)  # written again by the resumed training


def test_resume_without_a_checkpoint_sets_the_start_aside(alone, tmp_path):
    """A task with no finished checkpoint (made here by removing every checkpoint and summary.json
    of a finished copy): --resume moves its files to discarded/<time>/, as foda-train's restart does,
    keeps task.json, and trains again from env step 0 to the same numbers."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(alone["out"], out)
    task = out / "pendulum"
    shutil.rmtree(task / "checkpoints")
    (task / "summary.json").unlink()
    before = pd.read_csv(task / "metrics.csv")
    code, log = _cli(TINY + ["--method=sac", f"--run-dir={out}", "--resume", "--no-plots"])
    assert code == 0 and "pendulum: no finished checkpoint; its files are set aside in discarded/" in log, log[-3000:]
    (stamp,) = os.listdir(task / "discarded")
    kept = task / "discarded" / stamp
    assert not (kept / "task.json").exists() and (task / "task.json").exists()
    pd.testing.assert_frame_equal(pd.read_csv(kept / "metrics.csv"), before)
    again = pd.read_csv(task / "metrics.csv")
    pd.testing.assert_frame_equal(again[["run", "env_steps"] + COMPARED], before[["run", "env_steps"] + COMPARED])
