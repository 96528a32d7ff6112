"""foda_jax.analysis.agreement: two results folders compared method by method at one step."""
from __future__ import annotations

import numpy as np
import pytest

from foda_jax.analysis import agreement
from foda_jax.analysis.plot import load_runs
from tests.test_plot import write_run


def _folders(tmp_path):
    """A: sac returns at 3000 of 10, 20, 30 (runs also evaluated at 1000, 2000); B: 40, 50, 60,
    but B's seed 2 stopped at 2000 (value 55 there). foda only in A."""
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    for s, v in enumerate([10.0, 20.0, 30.0]):
        write_run(a, "cheetah-run", "sac", s, [0.0, v - 1, v])
        write_run(a, "cheetah-run", "foda", s, [0.0, 1.0, 2.0])
    write_run(b, "cheetah-run", "sac", 0, [0.0, 39.0, 40.0])
    write_run(b, "cheetah-run", "sac", 1, [0.0, 49.0, 50.0])
    write_run(b, "cheetah-run", "sac", 2, [0.0, 55.0])
    return a, b


def test_compare_at_the_common_step(tmp_path):
    a, b = _folders(tmp_path)
    rows = agreement.compare(load_runs(a), load_runs(b), reps=200)
    assert [(r["task"], r["variant"]) for r in rows] == [("cheetah-run", "sac")]  # foda only in A
    r = rows[0]
    assert r["at"] == 2000  # B's seed 2 reached 2000 only
    np.testing.assert_allclose([r["mean_a"], r["mean_b"]], [19.0, (39 + 49 + 55) / 3])
    np.testing.assert_allclose(r["std_a"], np.std([9.0, 19.0, 29.0]))
    assert r["poi"] == 1.0  # every B run above every A run
    # Welch's t by hand: (mean_b - mean_a) / sqrt(var_a/3 + var_b/3), sample variances
    va, vb = np.var([9.0, 19, 29], ddof=1), np.var([39.0, 49, 55], ddof=1)
    np.testing.assert_allclose(r["t"], (r["mean_b"] - r["mean_a"]) / np.sqrt(va / 3 + vb / 3))
    assert 0.0 < r["p"] < 0.05


def test_compare_at_a_given_step_and_identical_folders(tmp_path):
    a, _ = _folders(tmp_path)
    rows = agreement.compare(load_runs(a), load_runs(a), at=3000, reps=200)
    assert [r["variant"] for r in rows] == ["foda", "sac"]  # the paper's method order
    foda, sac = rows
    assert sac["diff"] == 0.0 and sac["poi"] == 0.5 and sac["p"] == pytest.approx(1.0)
    assert np.isnan(foda["t"]) and np.isnan(foda["p"])  # no spread in either group
    assert "| cheetah-run | sac | 3,000 |" in agreement.table(rows, "a", "a")


def test_cli_errors_are_one_line(tmp_path, capsys):
    a, _ = _folders(tmp_path)
    assert agreement.main([a, str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: no per-run CSVs") and "\n" not in err
    assert agreement.main([a, a, "--metric", "nope"]) == 2
    capsys.readouterr()
    _, b = _folders(tmp_path)
    assert agreement.main([a, b, "--at", "3000"]) == 2  # B's seed 2 was last evaluated at 2000
    err = capsys.readouterr().err.strip()
    assert "past the last evaluation of some run (2,000)" in err and "\n" not in err
