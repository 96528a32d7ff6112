"""foda_jax.analysis.plot end to end on a small synthetic results directory."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from foda_jax.analysis import figures, plot
from foda_jax.analysis.references import REFERENCES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = np.array([1000, 2000, 3000])


def write_run(out, task, variant, seed, returns, eta0=10.0):
    """One per-run CSV in compare's layout: <out>/<task>/<stem>_seed<k>.csv."""
    os.makedirs(os.path.join(out, task), exist_ok=True)
    stem = variant.replace(" eta0=", "_eta0-")
    pd.DataFrame({"task": task, "variant": variant, "method": variant.split()[0], "seed": seed, "eta0": eta0,
                  "lfiw_temp": 5.0, "env_steps": STEPS[:len(returns)], "eval_return": returns,
                  "train_return": np.zeros(len(returns))}).to_csv(
        os.path.join(out, task, f"{stem}_seed{seed}.csv"), index=False)


@pytest.fixture()
def results(tmp_path):
    """cheetah-run (DMC, return / 1000) and pendulum (table reference); sac 5 seeds, foda 3.

    Final returns: cheetah-run sac 100..500 -> 0.1..0.5, foda 600, 700, 800;
    pendulum sac at the random level, foda at the reference (normalised 0 and 1).
    """
    out = str(tmp_path / "res")
    pend = REFERENCES["pendulum"]
    for s in range(5):
        write_run(out, "cheetah-run", "sac", s, [0.0, 50.0, 100.0 * (s + 1)])
        write_run(out, "pendulum", "sac", s, [-1500.0, -1400.0, pend.random])
    for s in range(3):
        write_run(out, "cheetah-run", "foda", s, [0.0, 300.0, 600.0 + 100.0 * s])
        write_run(out, "pendulum", "foda", s, [-1500.0, -600.0, pend.reference])
    return out


def test_format_steps():
    assert [figures.format_steps(x) for x in (0, 500, 1000, 200_000, 1_500_000, 2_000_000)] == [
        "0", "500", "1k", "200k", "1.5M", "2M"]


def test_redraw_writes_every_output(results, capsys):
    """Every table and figure is written; the aggregates follow from the normalised finals."""
    assert plot.main([results, "--reps", "200"]) == 0
    names = ("all_runs.csv", "learning_curves.png", "final_scores.md", "iqm.md", "iqm.json", "iqm.png",
             "profiles.png", "profiles.json", "poi.md", "poi.json", "poi.png")
    for name in names:
        assert os.path.getsize(os.path.join(results, name)) > 0, name
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warning: foda has fewer than 5 seeds on cheetah-run (3), pendulum (3); "
                   "its confidence intervals rest on very few runs"]
    agg = json.load(open(os.path.join(results, "iqm.json")))
    assert agg["normalisation"]["cheetah-run"]["reference"] == 1000.0
    sac, foda = agg["methods"]["sac"], agg["methods"]["foda"]
    # sac: [.1 .. .5] and five 0s -> sorted [0,0,0,0,0,.1,.2,.3,.4,.5], k = 2 -> mean(0,0,0,.1,.2,.3) = 0.1
    assert sac["iqm"] == pytest.approx(0.1) and sac["mean"] == pytest.approx(0.15)
    # foda: [.6, .7, .8] and three 1s -> k = 1 -> mean(.7, .8, 1, 1) = 0.875
    assert foda["iqm"] == pytest.approx(0.875) and foda["mean"] == pytest.approx(0.85)
    assert (sac["runs"], sac["tasks"], foda["runs"]) == (10, 2, 6)
    (pair,) = json.load(open(os.path.join(results, "poi.json")))["pairs"]
    assert (pair["x"], pair["y"], pair["poi"]) == ("foda", "sac", 1.0)  # every foda run above every sac run
    prof = json.load(open(os.path.join(results, "profiles.json")))
    taus = np.array(prof["taus"])
    i = int(np.argmin(abs(taus - 0.35)))  # sac: cheetah-run 2 of 5 above, pendulum 0 -> (0.4 + 0) / 2
    assert prof["methods"]["sac"]["profile"][i] == pytest.approx(0.2)
    assert "| foda | 0.875 |" in open(os.path.join(results, "iqm.md")).read()
    assert "| foda | – | 1.00 [1.00, 1.00] |" in open(os.path.join(results, "poi.md")).read()


def test_curve_bands(results):
    """std band: mean -+ population std; ci band: a bootstrap interval of the mean inside the seeds' range."""
    df = plot.load_runs(results)
    std = plot.curves(df, "eval_return", "std")["cheetah-run"]["sac"]
    ci = plot.curves(df, "eval_return", "ci", reps=500)["cheetah-run"]["sac"]
    finals = 100.0 * np.arange(1, 6)
    assert std[4] == 5 and std[1][-1] == pytest.approx(300.0)
    assert (std[2][-1], std[3][-1]) == pytest.approx((300.0 - finals.std(), 300.0 + finals.std()))
    assert 100.0 <= ci[2][-1] < 300.0 < ci[3][-1] <= 500.0
    assert (ci[2][0], ci[3][0]) == (0.0, 0.0)  # all seeds equal at the first evaluation
    with pytest.raises(ValueError):
        plot.curves(df, "eval_return", "iqr")
    assert plot.main([results, "--reps", "50", "--band", "ci"]) == 0


def test_task_without_reference_needs_refs(results, tmp_path, capsys):
    """A task with no reference pair (Brax humanoid) fails with exit 2 naming it and --refs; a refs file fixes it."""
    for s in range(5):
        write_run(results, "humanoid", "sac", s, [100.0, 200.0, 300.0])
    assert plot.main([results, "--reps", "20"]) == 2
    err = capsys.readouterr().err
    assert "'humanoid'" in err and "--refs" in err and len(err.strip().splitlines()) == 1
    refs = tmp_path / "refs.csv"
    refs.write_text("task,random,reference\nhumanoid,100,500\n")
    assert plot.main([results, "--reps", "20", "--refs", str(refs)]) == 0
    agg = json.load(open(os.path.join(results, "iqm.json")))
    assert agg["normalisation"]["humanoid"] == {"random": 100.0, "reference": 500.0, "source": f"--refs {refs}"}
    assert plot.main([results, "--refs", str(tmp_path / "none.json")]) == 2


def test_grid_points_are_aggregated_apart(tmp_path):
    """An eta0 sweep's variants, and one variant name with two eta0 values (merged dirs), stay apart."""
    out = str(tmp_path / "sweep")
    for s in range(2):
        write_run(out, "cheetah-run", "foda eta0=5", s, [0.0, 100.0], eta0=5.0)
        write_run(out, "cheetah-run", "foda eta0=15", s, [0.0, 900.0], eta0=15.0)
    other = str(tmp_path / "other")
    for s in range(2):
        write_run(other, "cheetah-run", "sac", s, [0.0, 200.0], eta0=5.0)
        write_run(out, "cheetah-run", "sac", s, [0.0, 400.0], eta0=10.0)
    assert plot.main([out, other, "--reps", "20"]) == 0
    methods = json.load(open(os.path.join(out, "iqm.json")))["methods"]
    assert {v: m["iqm"] for v, m in methods.items()} == pytest.approx(
        {"foda eta0=5": 0.1, "foda eta0=15": 0.9, "sac eta0=5": 0.2, "sac eta0=10": 0.4})


def test_plot_runs_as_a_module_and_imports_no_experiments(results):
    """``python -m foda_jax.analysis.plot`` (``foda-plot``'s module) runs; foda_jax.analysis imports
    nothing of experiments or the CLI."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-m", "foda_jax.analysis.plot", results, "--reps", "20"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout and os.path.exists(os.path.join(results, "poi.md"))
    code = ("import sys, foda_jax.analysis.plot; bad = [m for m in sys.modules if m.startswith('experiments') or "
            "m in ('foda_jax.cli', 'foda_jax.runner', 'foda_jax.driver')]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_run_auc_is_the_trapezoid_mean_over_the_span():
    # steps 0, 1000, 3000; values 0, 100, 100: areas 50 * 1000 + 100 * 2000 = 250,000 over 3000 steps
    assert plot.run_auc([0, 1000, 3000], [0.0, 100.0, 100.0]) == pytest.approx(250_000 / 3000)
    assert plot.run_auc([5000], [7.0]) == 7.0
    with pytest.raises(ValueError):
        plot.run_auc([0, 0], [1.0, 2.0])
    with pytest.raises(ValueError):
        plot.run_auc([0, 1000], [1.0])


def test_auc_cuts_every_run_at_the_common_last_evaluation(results):
    """A run with an extra evaluation beyond the others is cut at the task's common last step;
    the areas, their table and their probability of improvement are written."""
    write_run(results, "cheetah-run", "foda", 3, [0.0, 300.0])  # this seed reached step 2000 only
    df = plot.load_runs(results)
    auc = plot.auc_scores(df, "eval_return")
    # every cheetah-run run is cut at 2000: sac (0 + 50) / 2 = 25; foda (0 + 300) / 2 = 150
    np.testing.assert_allclose(auc["cheetah-run"]["sac"], [25.0] * 5)
    np.testing.assert_allclose(auc["cheetah-run"]["foda"], [150.0] * 4)
    # pendulum keeps all three points: sac ((-1500 - 1400) / 2 + (-1400 + random) / 2) / 2
    r = REFERENCES["pendulum"].random
    np.testing.assert_allclose(auc["pendulum"]["sac"], [((-1500 - 1400) / 2 + (-1400 + r) / 2) / 2] * 5)
    assert plot.main([results, "--reps", "50"]) == 0
    out = json.load(open(os.path.join(results, "auc.json")))
    assert out["upto_steps"] == {"cheetah-run": 2000, "pendulum": 3000}
    (pair,) = out["pairs"]
    assert (pair["x"], pair["y"], pair["poi"]) == ("foda", "sac", 1.0)
    text = open(os.path.join(results, "auc.md")).read()
    assert "| cheetah-run | 2000 | 150 ± 0 (4) | 25.0 ± 0.0 (5) |" in text


def test_weight_summary_medians_per_run_then_over_seeds():
    """Each run's median over its learning chunks (all, and the last quarter of its steps), then the
    median and range over seeds; the factor's columns only where the factor is switched on."""
    from foda_jax.analysis import weights

    steps = np.array([1000, 2000, 3000, 4000, 5000])
    rows = []
    for seed, ess in enumerate(([np.nan, 0.9, 0.8, 0.7, 0.6], [np.nan, 0.5, 0.5, 0.4, 0.2],
                                [np.nan, 1.0, 0.9, 0.9, 0.9])):
        rows.append(pd.DataFrame({"task": "cheetah-run", "variant": "foda", "seed": seed, "env_steps": steps,
                                  "critic_loss": [np.nan, 1.0, 1.0, 1.0, 1.0], "ess": ess,
                                  "f_median": [np.nan, 1.1, 1.2, 1.3, 1.4 + seed],
                                  "f_q10": 1.0, "f_q90": 2.0}))
        rows.append(pd.DataFrame({"task": "cheetah-run", "variant": "sac", "seed": seed, "env_steps": steps,
                                  "critic_loss": [np.nan, 2.0, 2.0, 2.0, 2.0], "ess": 1.0,
                                  "f_median": 1.0, "f_q10": 1.0, "f_q90": 1.0}))
    got = {(r["variant"], r["window"], r["column"]): r for r in weights.weight_summary(pd.concat(rows))}
    # foda ess, all learning chunks (the first row logs no critic loss): per-run medians 0.75, 0.45, 0.9
    r = got["foda", "all", "ess"]
    assert (r["median"], r["lo"], r["hi"], r["seeds"], r["chunks"]) == pytest.approx((0.75, 0.45, 0.9, 3, 4))
    # late = env steps >= 2000 + 0.75 * 3000 = 4250: the last row alone -> 0.6, 0.2, 0.9
    r = got["foda", "late", "ess"]
    assert (r["median"], r["lo"], r["hi"], r["chunks"]) == pytest.approx((0.6, 0.2, 0.9, 1))
    assert got["foda", "late", "f_median"]["median"] == pytest.approx(2.4)  # 1.4, 2.4, 3.4
    assert got["sac", "all", "ess"]["median"] == 1.0
    assert ("sac", "all", "f_median") not in got  # sac's factor is 1 in every row: switched off
    text = weights.weights_markdown(list(got.values()), ["sac", "foda"])
    assert "| effective sample size of w / batch (`ess`) | 1 [1, 1] | 0.75 [0.45, 0.9] |" in text
    assert "| median of FoDA's factor f (`f_median`) | – | 1.25 [1.25, 1.25] |" in text.split("window `late`")[0]
