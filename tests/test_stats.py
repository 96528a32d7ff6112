"""experiments.stats against small examples worked out by hand."""
from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from experiments import stats as S


def test_iqm_hand_examples():
    """IQM drops floor(n/4) sorted scores at each end and averages the rest."""
    assert S.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean(3, 4, 5, 6)
    assert S.iqm(np.arange(1, 11)) == pytest.approx(5.5)  # k = 2: mean(3..8) = 33 / 6
    assert S.iqm([5.0, 1.0, 3.0]) == pytest.approx(3.0)  # n = 3 < 4: nothing trimmed
    assert S.iqm([7.0]) == pytest.approx(7.0)
    # pooled over tasks: [-50, 1, 2, 3, 4, 100], k = 1 -> mean(1, 2, 3, 4) = 2.5
    assert S.iqm([np.array([1.0, 100.0]), np.array([2.0, 3.0]), np.array([4.0, -50.0])]) == pytest.approx(2.5)
    assert [S.trimmed_count(n) for n in (1, 3, 4, 7, 8, 10, 13)] == [0, 0, 1, 1, 2, 2, 3]


def test_iqm_matches_rliable_convention():
    """rliable's IQM is scipy.stats.trim_mean(x, 0.25) of the pooled scores."""
    rng = np.random.default_rng(0)
    for n in range(1, 14):
        x = rng.normal(size=n)
        assert S.iqm(x) == pytest.approx(float(sps.trim_mean(x, 0.25)), rel=1e-12)


def test_iqm_rejects_bad_input():
    with pytest.raises(ValueError):
        S.iqm([])
    with pytest.raises(ValueError):
        S.iqm([1.0, np.nan])


def test_normalize_minmax():
    """Min-max over the task's own runs, or by a reference pair; constant -> 0."""
    a, b, c = S.normalize_minmax([[0.0, 5.0, 10.0], [2.0, 2.0], [-1.0, 1.0]])
    np.testing.assert_allclose(a, [0.0, 0.5, 1.0])
    np.testing.assert_allclose(b, [0.0, 0.0])
    np.testing.assert_allclose(c, [0.0, 1.0])
    (a,) = S.normalize_minmax([[0.0, 5.0, 10.0]], refs=[(0.0, 20.0)])
    np.testing.assert_allclose(a, [0.0, 0.25, 0.5])


def test_percentile_interval_hand():
    """Linear-interpolated percentiles of [0, 1, 2, 3, 4]: position q * (n - 1)."""
    r = np.array([4.0, 0.0, 2.0, 1.0, 3.0])
    assert S.percentile_interval(r, 0.5) == pytest.approx((1.0, 3.0))  # 25th, 75th
    assert S.percentile_interval(r, 0.9) == pytest.approx((0.2, 3.8))  # 5th, 95th


def test_stratified_resample_stays_within_tasks():
    """Each task keeps its run count and draws only its own runs."""
    rng = np.random.default_rng(1)
    a, b = np.array([0.0, 1.0, 2.0]), np.array([10.0, 11.0])
    for _ in range(50):
        ra, rb = S.stratified_resample([a, b], rng)
        assert len(ra) == 3 and len(rb) == 2
        assert set(ra) <= set(a) and set(rb) <= set(b)


def test_bootstrap_stratification_hand():
    """Tasks A = [0, 0], B = [1, 1]: every stratified resample pools to [0, 0, 1, 1],
    IQM (k = 1) = mean(0, 1) = 0.5, so the CI collapses to [0.5, 0.5]. (Resampling
    the four runs without strata would give IQMs of 0 or 1 as well.)"""
    est, lo, hi = S.stratified_bootstrap_ci([np.zeros(2), np.ones(2)], reps=500)
    assert (est, lo, hi) == pytest.approx((0.5, 0.5, 0.5))


def test_bootstrap_distribution_hand():
    """One task with runs [0, 1] (n = 2, so IQM = mean): a resample's mean is 0, 0.5
    or 1 with probability 1/4, 1/2, 1/4. The 2.5th percentile falls in the mass at
    0 and the 97.5th in the mass at 1, so the 95% CI is exactly (0, 1)."""
    reps = S.bootstrap_replicates([np.array([0.0, 1.0])], reps=4000, seed=3)
    assert set(np.unique(reps)) <= {0.0, 0.5, 1.0}
    for value, p in ((0.0, 0.25), (0.5, 0.5), (1.0, 0.25)):
        assert np.mean(reps == value) == pytest.approx(p, abs=0.03)
    assert S.percentile_interval(reps, 0.95) == (0.0, 1.0)
    est, lo, hi = S.stratified_bootstrap_ci([np.array([0.0, 1.0])], reps=4000, seed=3)
    assert (est, lo, hi) == (0.5, 0.0, 1.0)


def test_aggregate_hand():
    """Two tasks, two methods, two seeds each.

    t1: min 0, max 10 -> sac [0, 0.4], foda [0.8, 1.0];
    t2: min 2, max 6  -> sac [0, 1.0], foda [1.0, 0.5].
    sac pooled sorted [0, 0, 0.4, 1], k = 1 -> IQM 0.2;
    foda pooled sorted [0.5, 0.8, 1, 1] -> IQM 0.9.
    """
    final = {"t1": {"sac": np.array([0.0, 4.0]), "foda": np.array([8.0, 10.0])},
             "t2": {"sac": np.array([2.0, 6.0]), "foda": np.array([6.0, 4.0])}}
    out = S.aggregate(final, reps=300)
    assert out["sac"]["iqm"] == pytest.approx(0.2)
    assert out["foda"]["iqm"] == pytest.approx(0.9)
    for m in out.values():
        assert m["ci_low"] <= m["iqm"] <= m["ci_high"] and m["runs"] == 4 and m["tasks"] == 2
    # with references (0, 10) for both tasks: sac [0, .4, .2, .6] -> sorted [0, .2, .4, .6] -> 0.3
    out = S.aggregate(final, refs={"t1": (0.0, 10.0), "t2": (0.0, 10.0)}, reps=50)
    assert out["sac"]["iqm"] == pytest.approx(0.3)
