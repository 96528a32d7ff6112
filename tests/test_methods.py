"""Method-level checks: FoDA's Delta along stored episodes, eta0=inf == LFIW,
the LFIW discriminator ranks by density ratio, V learns MC returns, PER
sampling follows priorities, and every method trains (also vmapped together)."""
import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy import stats

from conftest import tiny
from foda_jax import networks, replay
from foda_jax import train, weighting
from foda_jax.agent import build
from foda_jax.config import LEARNERS, METHODS, hyper_for
from foda_jax.envs.base import EnvSpec
from foda_jax.train import learning


def _filled_state(cfg, steps, seed=0):
    """A TrainState whose buffer holds ``steps`` iterations of random-action data."""
    ag = build(cfg)
    st = train.init_state(ag, jax.random.PRNGKey(seed), hyper_for(cfg.method))
    upd = jax.jit(lambda s: train.update(ag, s))
    for _ in range(steps):
        st, _ = upd(st)
    return ag, st


def test_delta_is_the_sum_of_one_step_advantages_along_stored_episodes():
    cfg = tiny(env="pointmass", method="foda", warmup_steps=10_000, buffer_size=600)
    ag, st = _filled_state(cfg, 300)
    d = jax.tree_util.tree_map(np.asarray, st.replay.data)
    v = lambda o: np.asarray(ag.value.apply(st.value.params, jnp.asarray(o)))  # noqa: E731
    v_obs, v_next = v(d.obs), v(d.next_obs)
    n_checked, n_term = 0, 0
    start = 0
    for i in range(300):  # one env: slots are in time order
        if d.t[i] == 0:
            start = i
        assert d.t[i] == i - start
        if i > start:
            np.testing.assert_array_equal(d.obs[i], d.next_obs[i - 1])
        j = np.arange(start, i + 1)
        adv = d.reward[j] + np.where(d.terminated[j], 0.0, v_next[j]) - v_obs[j]
        explicit = adv.sum()
        delta = float(weighting.foda_delta(d.ret[i], d.terminated[i], v_next[i], v(d.s0[i:i + 1])[0]))
        np.testing.assert_allclose(delta, explicit, rtol=1e-4, atol=1e-3)
        n_checked += 1
        n_term += int(d.terminated[i])
    assert n_term > 0  # terminal transitions (which drop V(s')) were covered


def test_eta0_infinity_gives_exactly_the_lfiw_weights_and_f_nonnegative():
    cfg = tiny(method="foda", warmup_steps=10_000)
    ag, st = _filled_state(cfg, 150)
    idx = replay.sample(st.replay, jax.random.PRNGKey(1), cfg.batch_size)
    batch = replay.gather(st.replay, idx)
    key = jax.random.PRNGKey(2)
    w_lfiw, _ = train.compute_weights(ag, st.replace(hyper=hyper_for("lfiw")), batch, idx, st.env.t, key)
    w_inf, _ = train.compute_weights(ag, st.replace(hyper=hyper_for("foda", eta0=float("inf"))), batch, idx,
                                 st.env.t, key)
    np.testing.assert_array_equal(np.asarray(w_lfiw), np.asarray(w_inf))
    for eta0 in (0.01, 1.0, 10.0):
        w, m = train.compute_weights(ag, st.replace(hyper=hyper_for("foda", eta0=eta0)), batch, idx,
                                 st.env.t, key)
        assert float(m["f_min"]) >= 0.0 and np.all(np.asarray(w) >= 0)


def test_ablation_hyper_points():
    """foda-c and foda-v are foda's point with one part of Delta switched off, the same eta0 and learners."""
    for method, (c, v) in (("foda", (1.0, 1.0)), ("foda-c", (1.0, 0.0)), ("foda-v", (0.0, 1.0))):
        h = hyper_for(method, eta0=4.0)
        assert (float(h.delta_c), float(h.delta_v)) == (c, v), method
        assert float(h.omega_on) == 1.0 and float(h.inv_eta0) == np.float32(0.25), method
        assert float(h.lr_on) == float(h.remert_on) == float(h.remern_on) == 0.0, method
        assert LEARNERS[method] == LEARNERS["foda"]
    assert float(hyper_for("foda-c", foda_norm="code").inv_eta0) == np.float32(1 / 7.5)
    for method in ("sac", "lfiw", "foda-lr", "remert", "remern", "per"):  # unchanged: Delta's full form
        h = hyper_for(method)
        assert float(h.delta_c) == float(h.delta_v) == 1.0, method


def test_ablation_weights_match_a_numpy_reference():
    """One batch's weights: foda-c is omega * max(0, 1 + eta C), foda-v omega * max(0, 1 + eta D_V)
    with D_V = (1 - term) V(s') - V(s0), eta = 1 / (eta0 mean|Delta| + 1e-8); terminals included."""
    from experiments import bench

    cfg = tiny(method="foda", warmup_steps=0, buffer_size=256, fast_size=32, batch_size=32)
    ag = build(cfg)
    st = train.init_state(ag, jax.random.PRNGKey(0), hyper_for("foda"))
    st = st.replace(replay=bench.fill_replay(st.replay, jax.random.PRNGKey(1), 50))
    idx = replay.sample(st.replay, jax.random.PRNGKey(2), cfg.batch_size)
    batch = replay.gather(st.replay, idx)
    batch = batch.replace(terminated=jnp.arange(cfg.batch_size) % 3 == 0)  # a third are true terminals
    logits = np.asarray(ag.disc.apply(st.disc.params, batch.obs, batch.action), np.float64)
    p = 1.0 / (1.0 + np.exp(-logits / 5.0))
    omega = p / p.mean()
    v = lambda o: np.asarray(ag.value.apply(st.value.params, o), np.float64)  # noqa: E731
    ret, term = np.asarray(batch.ret, np.float64), np.asarray(batch.terminated)
    parts = {"foda-c": ret, "foda-v": np.where(term, 0.0, v(batch.next_obs)) - v(batch.s0)}
    key = jax.random.PRNGKey(3)
    w_foda, _ = train.compute_weights(ag, st, batch, idx, st.env.t, key)
    eta0 = 10.0
    for method, delta in parts.items():
        w, m = train.compute_weights(ag, st.replace(hyper=hyper_for(method, eta0=eta0)), batch, idx, st.env.t, key)
        eta = 1.0 / (eta0 * np.abs(delta).mean() + 1e-8)
        np.testing.assert_allclose(np.asarray(w), omega * np.maximum(0.0, 1.0 + eta * delta), rtol=1e-4, atol=1e-6,
                                   err_msg=method)
        np.testing.assert_allclose(float(m["delta_mean"]), delta.mean(), rtol=1e-4, atol=1e-5, err_msg=method)
        assert np.abs(np.asarray(w) - np.asarray(w_foda)).max() > 1e-3, method  # not foda's weights


def test_lfiw_discriminator_ranks_by_known_density_ratio():
    # fast ~ N(mu, I), slow ~ N(0, I): log ratio = mu.x - |mu|^2/2, monotone in mu.x
    rng = np.random.default_rng(0)
    mu = np.array([0.8, -0.4, 0.3], np.float32)
    net = networks.PairNet((32, 32))
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1, 1)))
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def loss(p, f, s):
        return weighting.discriminator_loss(net.apply(p, f[:, :2], f[:, 2:]), net.apply(p, s[:, :2], s[:, 2:]))[0]

    @jax.jit
    def step(p, o, f, s):
        g = jax.grad(loss)(p, f, s)
        u, o = tx.update(g, o, p)
        return optax.apply_updates(p, u), o

    for _ in range(600):
        f = rng.normal(size=(128, 3)).astype(np.float32) + mu
        s = rng.normal(size=(128, 3)).astype(np.float32)
        params, opt = step(params, opt, jnp.asarray(f), jnp.asarray(s))
    x = rng.normal(size=(2000, 3)).astype(np.float32) * 1.5
    logits = np.asarray(net.apply(params, jnp.asarray(x[:, :2]), jnp.asarray(x[:, 2:])))
    rho = stats.spearmanr(logits, x @ mu).correlation
    assert rho > 0.9, rho
    om = np.asarray(weighting.omega(jnp.asarray(logits), 5.0))
    assert stats.spearmanr(om, x @ mu).correlation > 0.9


def _chain(n=5):
    """Deterministic chain: state i -> i+1, reward 1 per step, terminal after state n-1."""
    def reset(key):
        i = jax.random.randint(key, (), 0, n)
        return i, jax.nn.one_hot(i, n)

    def step(i, a):
        j = i + 1
        return j, jax.nn.one_hot(jnp.minimum(j, n - 1), n), jnp.float32(1.0), j >= n
    return EnvSpec("chain", n, 1, 50, reset, step)


def test_value_net_learns_monte_carlo_returns_on_a_fixed_policy_chain():
    n, gamma = 5, 0.9
    cfg = tiny(env="chain", method="foda", total_steps=3000, warmup_steps=50, gamma=gamma, tau=0.05,
               critic_lr=3e-3, hidden=(32, 32), batch_size=64, buffer_size=3000)
    ag = build(cfg, env_spec=_chain(n))
    st, m = jax.jit(train.make_train(cfg, ag))(jax.random.PRNGKey(0), hyper_for("foda"))
    v_loss = np.asarray(m["v_loss"])
    assert v_loss[100:300].mean() > 3 * v_loss[-300:].mean()
    v = np.asarray(ag.value.apply(st.value.params, jnp.eye(n)))
    mc = np.array([sum(gamma**k for k in range(n - i)) for i in range(n)])
    np.testing.assert_allclose(v, mc, rtol=0.1, atol=0.15)


def test_per_sampling_follows_priorities_and_importance_weights():
    from test_replay import _batch, _example
    rs = replay.init(_example(), 8)
    for s in range(2):
        rs = replay.add(rs, _batch(3, s, [False] * 3, [s] * 3))  # 6 of 8 slots written
    pr = jnp.asarray([1.0, 2.0, 3.0, 4.0, 0.5, 6.0, 0.0, 0.0])
    rs = replay.set_priority(rs, jnp.arange(8), pr)
    alpha = 0.7
    n = 60_000
    idx = np.asarray(replay.sample_prioritized(rs, jax.random.PRNGKey(0), n, alpha))
    assert idx.max() < 6
    p = np.asarray(pr[:6]) ** alpha
    p = p / p.sum()
    counts = np.bincount(idx, minlength=6)
    chi2 = ((counts - n * p) ** 2 / (n * p)).sum()
    assert chi2 < stats.chi2.ppf(0.999, df=5), chi2
    np.testing.assert_allclose(replay.per_probabilities(rs, jnp.arange(6), alpha), p, rtol=1e-5)


def test_every_method_trains_pendulum_with_finite_losses_in_one_program():
    """sac, lfiw, foda, remert and remern share one compiled, vmapped program."""
    shared = [m for m in METHODS if m != "per"]
    learners = frozenset().union(*(LEARNERS[m] for m in shared))
    cfg = tiny(method="foda", learners=learners, total_steps=300)
    hs = [hyper_for(m) for m in shared] + [hyper_for("foda", eta0=15.0)]
    hyper = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *hs)
    keys = jax.random.split(jax.random.PRNGKey(0), len(hs))
    train_runs = jax.jit(jax.vmap(train.make_train(cfg)))
    st, m = train_runs(keys, hyper)
    assert np.asarray(m["w_std"]).shape == (len(hs), 300)
    assert np.all(np.asarray(st.nonfinite) == 0)
    learning = np.arange(300) >= cfg.warmup_steps  # metrics are NaN before learning starts
    for k, v in m.items():
        assert np.all(np.isfinite(np.asarray(v)[:, learning])), k
    w_std = np.asarray(m["w_std"])[:, -50:].mean(1)
    assert w_std[0] == 0.0 and np.all(w_std[1:] > 0)  # sac unweighted, the others not
    assert train_runs._cache_size() == 1


def test_per_trains_pendulum_with_finite_losses():
    cfg = tiny(method="per", total_steps=300)
    st, m = jax.jit(train.make_train(cfg))(jax.random.PRNGKey(0), hyper_for("per"))
    assert int(st.nonfinite) == 0
    for k, v in m.items():
        assert np.all(np.isfinite(np.asarray(v)[cfg.warmup_steps:])), k
    assert float(jnp.max(st.replay.priority)) > 0


def test_foda_learn_step_matches_a_reference_with_separate_forwards():
    # learn runs the discriminator once over [fast; batch] and V once over
    # [next_obs; s0]; the reference here runs each half as its own forward.
    from experiments import bench
    from foda_jax import sac

    cfg = tiny(method="foda", warmup_steps=0, buffer_size=512, fast_size=64)
    ag = build(cfg)
    st0 = train.init_state(ag, jax.random.PRNGKey(0), hyper_for("foda", 10.0, 5.0, "paper"))
    st0 = st0.replace(replay=bench.fill_replay(st0.replay, jax.random.PRNGKey(1), 200))
    st1, m = jax.jit(lambda s: train.learn(ag, s, s.env.t))(st0)

    @jax.jit
    def reference(st):
        h = st.hyper
        _, k_s, _, k_t, k_a = jax.random.split(st.key, 5)
        idx, fidx = learning._sample(ag, st, k_s)
        batch, fast = replay.gather(st.replay, idx), replay.gather(st.replay, fidx)

        def d_loss(p):
            return weighting.discriminator_loss(ag.disc.apply(p, fast.obs, fast.action),
                                        ag.disc.apply(p, batch.obs, batch.action))
        (loss, acc), g = jax.value_and_grad(d_loss, has_aux=True)(st.disc.params)
        disc = sac.apply_grads(st.disc, g, ag.critic_tx)
        omega = weighting.omega(ag.disc.apply(st.disc.params, batch.obs, batch.action), h.lfiw_temp)
        v = lambda o: ag.value.apply(st.value.params, o)  # noqa: E731
        delta = weighting.foda_delta(batch.ret, batch.terminated, v(batch.next_obs), v(batch.s0))
        f, eta = weighting.foda_factor_paper(delta, h.inv_eta0)
        w = omega * f
        critic = learning._sac_step(ag, st, batch, w, (k_t, k_a))[0].critic
        ref = dict(disc_loss=loss, disc_acc=acc, eta=eta, delta_mean=jnp.mean(delta), f_min=jnp.min(f),
                   w_mean=jnp.mean(w), w_std=jnp.std(w), w_max=jnp.max(w))
        return disc, critic, ref

    disc, critic, ref = reference(st0)
    assert float(ref["w_std"]) > 0.05  # omega and f really vary over the batch
    for k, v in ref.items():
        np.testing.assert_allclose(np.asarray(m[k]), np.asarray(v), rtol=1e-5, atol=1e-6, err_msg=k)
    for name, got, want in (("disc", st1.disc.params, disc.params), ("critic", st1.critic.params, critic.params)):
        for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6, err_msg=name)
    moved = max(float(jnp.max(jnp.abs(x - y))) for x, y in
                zip(jax.tree_util.tree_leaves(st1.disc.params), jax.tree_util.tree_leaves(st0.disc.params)))
    assert moved > 1e-5  # the discriminator was updated
