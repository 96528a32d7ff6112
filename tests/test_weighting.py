"""Each weight formula against an independent NumPy reference on random batches."""
import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import weighting

RNG = np.random.default_rng(42)
N = 64


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def test_omega_matches_reference():
    logits = RNG.normal(0, 3, N).astype(np.float32)
    for T in (0.5, 1.0, 5.0):
        p = _sigmoid(logits / T)
        np.testing.assert_allclose(weighting.omega(jnp.asarray(logits), T), p / p.mean(), rtol=1e-5)


def test_omega_finite_where_every_sigmoid_underflows():
    # f/T below about -104: float32 sigmoid is 0 for every sample, the plain ratio is 0/0
    logits = jnp.asarray([-600.0, -700.0, -650.0, -800.0], jnp.float32)
    w = np.asarray(weighting.omega(logits, 5.0))
    assert np.all(np.isfinite(w))
    x = np.asarray(logits, np.float64) / 5.0  # sigmoid(x) ~ exp(x) there
    np.testing.assert_allclose(w, np.exp(x - x.max()) / np.exp(x - x.max()).mean(), rtol=1e-4)
    np.testing.assert_allclose(w.mean(), 1.0, rtol=1e-5)


def test_factor_stats_matches_reference():
    f = RNG.uniform(0, 2, N).astype(np.float32)
    delta = RNG.normal(size=N).astype(np.float32)
    t = RNG.integers(0, 1000, N).astype(np.int32)
    s = {k: float(v) for k, v in weighting.factor_stats(jnp.asarray(f), jnp.asarray(delta), jnp.asarray(t)).items()}
    q = np.quantile(f, [0.1, 0.5, 0.9])
    np.testing.assert_allclose([s["f_q10"], s["f_median"], s["f_q90"]], q, rtol=1e-5)
    assert s["f_below1"] == np.mean(f < 1) and s["delta_neg"] == np.mean(delta < 0)
    np.testing.assert_allclose(s["f_t_corr"], np.corrcoef(f, t)[0, 1], rtol=1e-4)
    const = weighting.factor_stats(jnp.ones(N), jnp.asarray(delta), jnp.asarray(t))  # f = 1 (lfiw runs)
    assert float(const["f_t_corr"]) == 0.0 and float(const["f_below1"]) == 0.0


def test_discriminator_loss_matches_bce():
    f, s = RNG.normal(size=N).astype(np.float32), RNG.normal(size=N).astype(np.float32)
    loss, acc = weighting.discriminator_loss(jnp.asarray(f), jnp.asarray(s))
    ref = 0.5 * (np.mean(-np.log(_sigmoid(f))) + np.mean(-np.log(1 - _sigmoid(s))))
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
    np.testing.assert_allclose(float(acc), 0.5 * ((f > 0).mean() + (s <= 0).mean()), rtol=1e-6)


def test_foda_delta_and_paper_factor():
    ret, vn, v0 = (RNG.normal(size=N).astype(np.float32) for _ in range(3))
    term = RNG.random(N) < 0.2
    delta = np.asarray(weighting.foda_delta(jnp.asarray(ret), jnp.asarray(term), jnp.asarray(vn), jnp.asarray(v0)))
    ref = ret + np.where(term, 0.0, vn) - v0
    np.testing.assert_allclose(delta, ref, rtol=1e-6, atol=1e-6)
    for eta0 in (5.0, 10.0, 15.0, 0.3):
        f, eta = weighting.foda_factor_paper(jnp.asarray(ref), 1.0 / eta0)
        eta_ref = 1.0 / (eta0 * np.abs(ref).mean() + 1e-8)
        np.testing.assert_allclose(float(eta), eta_ref, rtol=1e-5)
        np.testing.assert_allclose(f, np.maximum(0, 1 + eta_ref * ref), rtol=1e-5, atol=1e-6)
        assert np.all(np.asarray(f) >= 0)
    f, eta = weighting.foda_factor_paper(jnp.asarray(ref), 0.0)  # eta0 = inf: exactly off
    assert float(eta) == 0.0 and np.all(np.asarray(f) == 1.0)


def test_foda_delta_coefficients_against_hand_computed_arrays():
    # C, term, V(s'), V(s0); the 2nd and 4th transitions are true terminals (V(s') dropped)
    ret = jnp.asarray([1.0, 2.0, -0.5, 3.0])
    term = jnp.asarray([False, True, False, True])
    vn = jnp.asarray([0.5, 4.0, 1.5, -2.0])
    v0 = jnp.asarray([0.25, 1.0, -1.0, 0.5])
    cases = {(1.0, 1.0): [1.25, 1.0, 2.0, 2.5],  # foda: C + (1-term) V(s') - V(s0)
             (1.0, 0.0): [1.0, 2.0, -0.5, 3.0],  # foda-c: C alone
             (0.0, 1.0): [0.25, -1.0, 2.5, -0.5],  # foda-v: (1-term) V(s') - V(s0) alone
             (2.0, 0.5): [2.125, 3.5, 0.25, 5.75]}
    for (c, v), want in cases.items():
        got = weighting.foda_delta(ret, term, vn, v0, jnp.float32(c), jnp.float32(v))
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want, np.float32), err_msg=f"c={c} v={v}")
    np.testing.assert_array_equal(np.asarray(weighting.foda_delta(ret, term, vn, v0)),
                                  np.asarray(cases[(1.0, 1.0)], np.float32))


def test_foda_delta_with_unit_coefficients_is_bit_identical_to_the_paper_expression():
    rng = np.random.default_rng(7)
    n = 4096
    ret = jnp.asarray(rng.normal(0, 30, n).astype(np.float32))
    vn, v0 = (jnp.asarray(rng.normal(0, 10, n).astype(np.float32)) for _ in range(2))
    term = jnp.asarray(rng.random(n) < 0.3)

    @jax.jit
    def paper(ret, term, vn, v0):
        return ret + (1.0 - term.astype(jnp.float32)) * vn - v0

    ours = jax.jit(weighting.foda_delta)  # c and v traced, as Hyper fields are
    one = jnp.float32(1.0)
    want = np.asarray(paper(ret, term, vn, v0))
    np.testing.assert_array_equal(np.asarray(ours(ret, term, vn, v0, one, one)), want)
    np.testing.assert_array_equal(np.asarray(jax.vmap(ours, (None,) * 4 + (0, 0))(
        ret, term, vn, v0, jnp.ones(2), jnp.ones(2)))[1], want)  # as a vmapped run axis
    np.testing.assert_array_equal(np.asarray(weighting.foda_delta(ret, term, vn, v0)), np.asarray(
        ret + (1.0 - term.astype(jnp.float32)) * vn - v0))


def test_foda_code_factor():
    delta = RNG.normal(size=N).astype(np.float32)
    f, _ = weighting.foda_factor_code(jnp.asarray(delta), 1.0 / 7.5)
    a = np.maximum(delta, 0)
    np.testing.assert_allclose(f, 1 + 7.5 * a / (a.sum() + 1e-5), rtol=1e-5)
    f, _ = weighting.foda_factor_code(jnp.asarray(delta), 0.0)
    assert np.all(np.asarray(f) == 1.0)


def test_remert_tau_matches_reference():
    h = RNG.integers(0, 1000, N).astype(np.float32)
    k, b, lo, hi = 3.0, -0.3, 0.6, 1.5
    tau = np.clip(k * (1 - h / h.max()) + b, lo, hi)
    np.testing.assert_allclose(weighting.remert_tau(jnp.asarray(h), k, b, lo, hi), tau / tau.mean(), rtol=1e-5)


def test_remern_weight_and_target():
    err = np.abs(RNG.normal(size=N)).astype(np.float32)
    td = np.abs(RNG.normal(size=N)).astype(np.float32)
    term = RNG.random(N) < 0.3
    g, temp = 0.99, 3.0
    np.testing.assert_allclose(weighting.errnet_target(jnp.asarray(td), jnp.asarray(term), jnp.asarray(err), g),
                               td + g * np.where(term, 0, err), rtol=1e-6)
    z = -g * np.where(term, 0, err) / temp
    e = N * np.exp(z - z.max()) / np.exp(z - z.max()).sum()
    np.testing.assert_allclose(weighting.remern_weight(jnp.asarray(term), jnp.asarray(err), g, temp), e, rtol=1e-5)


def test_per_weight_and_ess():
    prob = RNG.dirichlet(np.ones(N)).astype(np.float32)
    size, beta = 1000.0, 0.4
    w = (size * prob) ** -beta
    np.testing.assert_allclose(weighting.per_weight(jnp.asarray(prob), size, beta), w / w.max(), rtol=1e-5)
    w = RNG.uniform(0, 3, N).astype(np.float32)
    np.testing.assert_allclose(float(weighting.effective_sample_size(jnp.asarray(w))),
                               w.sum() ** 2 / (w**2).sum() / N, rtol=1e-5)
    assert float(weighting.effective_sample_size(jnp.ones(N))) == 1.0
