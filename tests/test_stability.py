"""foda_jax.analysis.stability: drops below a run's best, on hand-made runs."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from foda_jax.analysis import stability


def test_run_drops_counts_the_second_half_only():
    # midpoint 3: the evaluations at 4 and 5 count; 25 < 0.5 * 60 is a drop, 20 at step 3 is not counted
    assert stability.run_drops([1, 2, 3, 4, 5], [10.0, 50, 20, 60, 25]) == (25.0, 1)
    assert stability.run_drops([1, 2, 3, 4, 5], [10.0, 50, 20, 60, 25], frac=0.3) == (25.0, 0)
    assert stability.run_drops([7], [3.0]) == (3.0, 0)
    low, n = stability.run_drops([], [])
    assert np.isnan(low) and n == 0
    with pytest.raises(ValueError):
        stability.run_drops([1, 2], [1.0])


def _rows(variant, seed, evals, w_max, ess):
    """A run's CSV rows: evaluation rows at 100..500 and learning-chunk rows at 150..450."""
    ev = pd.DataFrame({"task": "t", "variant": variant, "seed": seed, "env_steps": [100, 200, 300, 400, 500],
                       "eval_return": evals, "critic_loss": np.nan, "w_max": np.nan, "ess": np.nan})
    ch = pd.DataFrame({"task": "t", "variant": variant, "seed": seed, "env_steps": [150, 250, 350, 450],
                       "eval_return": np.nan, "critic_loss": 0.1, "w_max": w_max, "ess": ess})
    return [ev, ch]


def test_summary_and_table():
    df = pd.concat(_rows("sac", 0, [1.0, 5, 6, 7, 8], [1.0] * 4, [1.0] * 4)
                   + _rows("lfiw", 0, [1.0, 5, 6, 2, 8], [2.0, 9.0, 3.0, 4.0], [0.9, 0.1, 0.5, 0.4])
                   + _rows("lfiw", 1, [1.0, 5, 6, 7, 1], [2.0, 2.0, 30.0, 5.0], [0.9, 0.9, 0.2, 0.3]),
                   ignore_index=True)
    rows = {r["variant"]: r for r in stability.stability_summary(df)}
    assert (rows["sac"]["drops"], rows["sac"]["lowest"], rows["sac"]["w_max"]) == (0, 7.0, 1.0)
    lf = rows["lfiw"]
    # seed 0: second half (steps > 300) holds 2 (< 0.5 * 6, a drop) and 8; seed 1: 7 and 1 (a drop)
    assert (lf["runs"], lf["runs_dropped"], lf["drops"], lf["lowest"], lf["lowest_median"]) == (2, 2, 2, 1.0, 1.5)
    # chunks after step 300: seed 0 w_max 3, 4 / ess .5, .4; seed 1 w_max 30, 5 / ess .2, .3 (the 9.0 is earlier)
    assert (lf["w_max"], lf["w_max_median"]) == (30.0, 17.0)
    assert (lf["ess_min"], lf["ess_median"]) == pytest.approx((0.2, 0.3))
    md = stability.stability_markdown(list(rows.values()), ["lfiw", "sac"])
    assert md.index("| lfiw | 2 | 2 | 2 | 1 (1.5) | 30 (17) | 0.2 (0.3) |") < md.index("| sac |")


def test_a_window_replaces_the_second_half():
    # window (1, 3]: the evaluations at 2 and 3; 20 < 0.5 * 50 is a drop
    assert stability.run_drops([1, 2, 3, 4, 5], [10.0, 50, 20, 60, 25], window=(1, 3)) == (20.0, 1)
    low, n = stability.run_drops([1, 2], [1.0, 2.0], window=(5, 9))
    assert np.isnan(low) and n == 0
    df = pd.concat(_rows("lfiw", 0, [1.0, 5, 6, 2, 8], [2.0, 9.0, 3.0, 4.0], [0.9, 0.1, 0.5, 0.4]), ignore_index=True)
    (r,) = stability.stability_summary(df, window=(100, 300))
    assert (r["drops"], r["lowest"], r["w_max"], r["ess_min"]) == (0, 5.0, 9.0, pytest.approx(0.1))
    assert "env steps in (100, 300]" in stability.stability_markdown([r], ["lfiw"], window=(100, 300))


def test_cli(tmp_path, capsys):
    from experiments.diagnostics.stability import main
    from tests.test_plot import write_run

    d = str(tmp_path / "r")
    write_run(d, "cheetah-run", "sac", 0, [1.0, 5.0, 2.0])
    assert main([d]) == 0
    assert "| sac | 1 | 1 | 1 | 2 (2) | – (–) | – (–) |" in capsys.readouterr().out
    assert main([d, "--from", "5"]) == 2
    assert main([str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "error: no per-run CSVs" in err


def test_drops_on_the_normalised_scale_for_negative_and_positive_tasks():
    """Pendulum (random -1226.7, reference -150): a run at its solved level, -160 to -150, has no
    drop on the normalised scale, though raw -160 < 0.5 x -150; -900 (normalised 0.30 against
    the best 1.0) is one. A DMC task (random 0, reference 1000) reads as raw returns."""
    def run(task, seed, evals):
        return pd.DataFrame({"task": task, "variant": "sac", "seed": seed, "env_steps": [100, 200, 300, 400, 500],
                             "eval_return": evals})
    df = pd.concat([run("pendulum", 0, [-1200.0, -400, -150, -160, -155]),
                    run("pendulum", 1, [-1200.0, -400, -150, -900, -155]),
                    run("cheetah-run", 0, [100.0, 600, 800, 300, 790]),
                    run("unknown-task", 0, [-10.0, -5, -1, -3, -1])], ignore_index=True)
    rows = {r["task"]: r for r in stability.stability_summary(df)}
    assert (rows["pendulum"]["runs_dropped"], rows["pendulum"]["drops"], rows["pendulum"]["lowest"]) == (1, 1, -900.0)
    assert rows["pendulum"]["normalised"] and rows["cheetah-run"]["drops"] == 1
    # without a reference: raw returns, where every negative evaluation (-3 and -1 < 0.5 x -1)
    # counts as a drop; the table says so
    assert not rows["unknown-task"]["normalised"] and rows["unknown-task"]["drops"] == 2
    md = stability.stability_markdown(list(rows.values()), ["sac"])
    assert "unknown-task (no reference: drops judged on raw returns)" in md and "pendulum\n" in md
