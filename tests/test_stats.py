"""foda_jax.analysis statistics against small examples worked out by hand."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats as sps

from foda_jax.analysis import aggregate as A
from foda_jax.analysis import references as R
from foda_jax.analysis import stats as S


def test_iqm_hand_examples():
    """IQM drops floor(n/4) sorted scores at each end and averages the rest."""
    assert S.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean(3, 4, 5, 6)
    assert S.iqm(np.arange(1, 11)) == pytest.approx(5.5)  # k = 2: mean(3..8) = 33 / 6
    assert S.iqm([5.0, 1.0, 3.0]) == pytest.approx(3.0)  # n = 3 < 4: nothing trimmed
    assert S.iqm([7.0]) == pytest.approx(7.0)
    # pooled over tasks: [-50, 1, 2, 3, 4, 100], k = 1 -> mean(1, 2, 3, 4) = 2.5
    assert S.iqm([np.array([1.0, 100.0]), np.array([2.0, 3.0]), np.array([4.0, -50.0])]) == pytest.approx(2.5)
    assert [S.trimmed_count(n) for n in (1, 3, 4, 7, 8, 10, 13)] == [0, 0, 1, 1, 2, 2, 3]
    # the same pooled scores: mean = 60 / 6 = 10
    assert S.mean_score([np.array([1.0, 100.0]), np.array([2.0, 3.0]), np.array([4.0, -50.0])]) == pytest.approx(10.0)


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
    with pytest.raises(ValueError):
        S.mean_score([])


def test_performance_profile_hand():
    """A = [0.1, 0.5, 0.9, 0.3], B = [0.2, 0.8]; strict '>' and each task weighing 1/2.

    tau = 0: A 4/4, B 2/2 -> 1; tau = 0.25: A 3/4, B 1/2 -> 0.625;
    tau = 0.5 (0.5 itself not above): A 1/4, B 1/2 -> 0.375; tau = 0.85: A 1/4, B 0 -> 0.125.
    (Pooling the 6 runs would give 4/6 at tau = 0.25.)
    """
    prof = S.performance_profile([np.array([0.1, 0.5, 0.9, 0.3]), np.array([0.2, 0.8])], [0.0, 0.25, 0.5, 0.85])
    np.testing.assert_allclose(prof, [1.0, 0.625, 0.375, 0.125])


def test_profile_band_hand():
    """One task with runs [0, 1], tau = 0.5: a resample's profile is 0, 0.5 or 1
    (probabilities 1/4, 1/2, 1/4), so the 95% band is exactly (0, 1); at tau = -1 every
    resample scores 1, so the band collapses there."""
    prof, lo, hi = S.profile_with_band([np.array([0.0, 1.0])], [-1.0, 0.5], reps=2000, seed=1)
    np.testing.assert_allclose(prof, [1.0, 0.5])
    np.testing.assert_allclose(lo, [1.0, 0.0])
    np.testing.assert_allclose(hi, [1.0, 1.0])


def test_probability_of_improvement_hand():
    """Task 1: X = [1, 3], Y = [2, 2]: 2 of 4 pairs X higher -> 0.5.
    Task 2: X = [1, 2], Y = [2]: 1 < 2 (0), 2 = 2 (a tie, 1/2) -> 0.25.
    Average over tasks: 0.375; P(Y > X) = 0.625 (ties count 1/2 both ways)."""
    x = [np.array([1.0, 3.0]), np.array([1.0, 2.0])]
    y = [np.array([2.0, 2.0]), np.array([2.0])]
    assert S.pairwise_win_rate(x[0], y[0]) == pytest.approx(0.5)
    assert S.pairwise_win_rate(x[1], y[1]) == pytest.approx(0.25)
    assert S.probability_of_improvement(x, y) == pytest.approx(0.375)
    assert S.probability_of_improvement(y, x) == pytest.approx(0.625)
    with pytest.raises(ValueError):
        S.probability_of_improvement(x, y[:1])


def test_poi_ci_hand():
    """X = [0, 1] against Y = [0.5] on one task: P = 0.5; X's resamples give 0, 0.5 or 1
    (1/4, 1/2, 1/4), so the CI is (0, 1). X always above Y collapses the CI to 1."""
    assert S.poi_ci([np.array([0.0, 1.0])], [np.array([0.5])], reps=2000) == (0.5, 0.0, 1.0)
    assert S.poi_ci([np.ones(3), np.ones(2)], [np.zeros(2), np.zeros(4)], reps=200) == (1.0, 1.0, 1.0)


def test_percentile_interval_hand():
    """Linear-interpolated percentiles of [0, 1, 2, 3, 4]: position q * (n - 1)."""
    r = np.array([4.0, 0.0, 2.0, 1.0, 3.0])
    assert S.percentile_interval(r, 0.5) == pytest.approx((1.0, 3.0))  # 25th, 75th
    assert S.percentile_interval(r, 0.9) == pytest.approx((0.2, 3.8))  # 5th, 95th
    lo, hi = S.percentile_interval(np.stack([r, 10 * r], axis=1), 0.5)  # [reps, T] -> [T]
    np.testing.assert_allclose(lo, [1.0, 10.0])
    np.testing.assert_allclose(hi, [3.0, 30.0])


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


def test_seed_mean_band_hand():
    """Step 1: seeds [0, 1] -> resampled means 0, 0.5, 1 -> band (0, 1); step 2: both
    seeds 3 -> (3, 3); step 3: one seed never evaluated (NaN) -> the other's value 5."""
    lo, hi = S.seed_mean_band(np.array([[0.0, 1.0], [3.0, 3.0], [5.0, np.nan]]), reps=2000)
    np.testing.assert_allclose(lo, [0.0, 3.0, 5.0])
    np.testing.assert_allclose(hi, [1.0, 3.0, 5.0])


def test_references_rules():
    """DMC: return / 1000; success: as it is; builtin/Brax from the table; others need --refs."""
    assert R.reference_for("cheetah-run", "eval_return")[:2] == (0.0, 1000.0)
    assert R.reference_for("pick-place", "eval_success")[:2] == (0.0, 1.0)
    assert R.reference_for("hopper", "eval_return")[:2] == (-20.272305, 3234.3)
    assert R.reference_for("pendulum", "eval_return") is R.REFERENCES["pendulum"]
    for task, metric in (("humanoid", "eval_return"), ("pick-place", "eval_return")):
        with pytest.raises(ValueError, match=f"'{task}'.*--refs"):
            R.reference_for(task, metric)
    own = {"humanoid": R.Reference(5.0, 5005.0, "mine"), "cheetah-run": R.Reference(10.0, 510.0, "mine")}
    assert R.reference_for("humanoid", "eval_return", own)[:2] == (5.0, 5005.0)
    np.testing.assert_allclose(R.normalise([10.0, 260.0, 510.0], R.reference_for("cheetah-run", "eval_return", own)),
                               [0.0, 0.5, 1.0])
    assert all(r.source and r.reference != r.random for r in R.REFERENCES.values())


def test_load_refs_json_and_csv(tmp_path):
    """Both file forms give the same pairs; a malformed or constant pair is a clear ValueError."""
    js, cs = tmp_path / "r.json", tmp_path / "r.csv"
    js.write_text(json.dumps({"humanoid": [5, 5005], "ant": {"random": -1, "reference": 99}}))
    cs.write_text("task,random,reference\nhumanoid,5,5005\nant,-1,99\n")
    for path in (js, cs):
        refs = R.load_refs(str(path))
        assert {t: r[:2] for t, r in refs.items()} == {"humanoid": (5.0, 5005.0), "ant": (-1.0, 99.0)}
    for bad in ('{"ant": [1]}', '{"ant": [2, 2]}', "task,low\nant,1\n", '{"ant": ['):
        js.write_text(bad)
        with pytest.raises(ValueError, match="--refs"):
            R.load_refs(str(js))
    with pytest.raises(FileNotFoundError):
        R.load_refs(str(tmp_path / "missing.json"))


def test_aggregate_hand():
    """Two tasks with reference (0, 10), two methods, two seeds each.

    sac t1 [0, 4], t2 [2, 6] -> [0, .4, .2, .6] -> sorted [0, .2, .4, .6], k = 1 -> IQM 0.3, mean 0.3;
    foda t1 [8, 10], t2 [6, 4] -> [.8, 1, .6, .4] -> IQM mean(.6, .8) = 0.7, mean 0.7.
    """
    final = {"t1": {"sac": np.array([0.0, 4.0]), "foda": np.array([8.0, 10.0])},
             "t2": {"sac": np.array([2.0, 6.0]), "foda": np.array([6.0, 4.0])}}
    refs = {t: R.Reference(0.0, 10.0, "test") for t in final}
    normed, used = A.normalise_final(final, "eval_return", refs)
    assert used == refs
    out = A.aggregate(normed, ["sac", "foda"], reps=300)
    assert (out["sac"]["iqm"], out["sac"]["mean"]) == pytest.approx((0.3, 0.3))
    assert (out["foda"]["iqm"], out["foda"]["mean"]) == pytest.approx((0.7, 0.7))
    for m in out.values():
        assert m["ci_low"] <= m["iqm"] <= m["ci_high"] and m["runs"] == 4 and m["tasks"] == 2
        assert m["mean_ci_low"] <= m["mean"] <= m["mean_ci_high"]
    # P(foda > sac): t1 foda [.8, 1] vs sac [0, .4]: 4 of 4 pairs; t2 foda [.6, .4] vs sac [.2, .6]:
    # .6 > .2, .6 = .6 (1/2), .4 > .2, .4 < .6 -> 2.5 / 4; over the tasks (1 + 0.625) / 2 = 0.8125
    (pair,) = A.improvement_pairs(normed, ["foda", "sac"], reps=200)
    assert (pair["x"], pair["y"], pair["tasks"]) == ("foda", "sac", 2)
    assert pair["poi"] == pytest.approx(0.8125)
    assert pair["ci_low"] <= pair["poi"] <= pair["ci_high"]


def test_random_level_methods_stay_near_zero():
    """Two methods at the random level of a DMC task (returns 1-4 of 1000) get
    overlapping intervals near 0: fixed references do not stretch noise to [0, 1]."""
    final = {"cheetah-run": {"sac": np.array([1.0, 2.0, 1.5, 1.2, 2.2]), "foda": np.array([3.0, 4.0, 3.5, 3.2, 3.9])}}
    normed, _ = A.normalise_final(final, "eval_return")
    out = A.aggregate(normed, ["sac", "foda"], reps=300)
    assert out["sac"]["ci_high"] < 0.005 and out["foda"]["ci_high"] < 0.005
    assert abs(out["foda"]["iqm"] - out["sac"]["iqm"]) < 0.003


def test_few_seed_warnings():
    final = {"a": {"sac": np.zeros(3), "foda": np.zeros(5)}, "b": {"sac": np.zeros(5), "foda": np.zeros(4)}}
    assert A.few_seed_warnings(final, ["sac", "foda"]) == [
        "warning: sac has fewer than 5 seeds on a (3); its confidence intervals rest on very few runs",
        "warning: foda has fewer than 5 seeds on b (4); its confidence intervals rest on very few runs"]


def test_pairs_use_common_tasks_only():
    """P(X > Y) is taken over the tasks both variants ran."""
    normed = {"a": {"x": np.array([1.0]), "y": np.array([0.0])}, "b": {"x": np.array([0.0])}}
    (pair,) = A.improvement_pairs(normed, ["x", "y"], reps=20)
    assert (pair["poi"], pair["tasks"]) == (1.0, 1)


def test_builtin_references_match_measurement():
    """The table's random returns of pendulum and pointmass, and pointmass's reference
    (a controller heading straight for the origin), re-measured on 2,000 episodes."""
    import jax
    import jax.numpy as jnp

    from foda_jax.envs.builtin import pendulum, pointmass

    def mean_return(spec, policy):
        def episode(key):
            k0, k1 = jax.random.split(key)
            inner, obs = spec.reset(k0)

            def step(carry, k):
                inner, obs, ret, done = carry
                inner, obs, r, term = spec.step(inner, policy(obs, k, spec.act_dim))
                return (inner, obs, ret + jnp.where(done, 0.0, r), done | term), None

            carry, _ = jax.lax.scan(step, (inner, obs, 0.0, False), jax.random.split(k1, spec.episode_length))
            return carry[2]
        return float(jnp.mean(jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(7), 2000))))

    uniform = lambda obs, k, n: jax.random.uniform(k, (n,), minval=-1.0, maxval=1.0)  # noqa: E731
    straight = lambda obs, k, n: -obs / jnp.maximum(jnp.linalg.norm(obs), 1e-6)  # noqa: E731
    assert mean_return(pendulum(), uniform) == pytest.approx(R.REFERENCES["pendulum"].random, abs=25.0)
    assert mean_return(pointmass(), uniform) == pytest.approx(R.REFERENCES["pointmass"].random, abs=4.0)
    assert mean_return(pointmass(), straight) == pytest.approx(R.REFERENCES["pointmass"].reference, abs=0.2)


def test_cross_check_with_rliable_metrics():
    """Where rliable is installed: its IQM and probability of improvement on a fixed
    score matrix [runs, tasks] equal ours (rliable's library module is not needed)."""
    metrics = pytest.importorskip("rliable.metrics")
    x = np.array([[0.1, 0.5], [0.3, 0.9], [0.2, 0.4], [0.8, 0.6]])
    y = np.array([[0.2, 0.5], [0.1, 0.3], [0.2, 0.7]])
    assert S.iqm(x) == pytest.approx(metrics.aggregate_iqm(x))
    assert S.mean_score(x) == pytest.approx(metrics.aggregate_mean(x))
    assert S.probability_of_improvement(list(x.T), list(y.T)) == pytest.approx(
        metrics.probability_of_improvement(x, y))
