"""SAC losses against a NumPy reference on a tiny batch (independent forward pass)."""
import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import networks, sac
from foda_jax.envs.wrapper import Transition


def _mlp_np(params, x):
    """Plain NumPy forward pass of a flax MLP's Dense layers (ReLU between)."""
    layers = sorted(params, key=lambda k: int(k.split("_")[1]))
    for i, name in enumerate(layers):
        x = x @ np.asarray(params[name]["kernel"]) + np.asarray(params[name]["bias"])
        if i < len(layers) - 1:
            x = np.maximum(x, 0)
    return x


def _critic_np(cparams, obs, act):
    """[K, B] Q values from the ensemble params (leading member axis)."""
    p = cparams["params"]["VmapQNet_0"]["MLP_0"]
    k = next(iter(p.values()))["kernel"].shape[0]
    x = np.concatenate([obs, act], -1)
    return np.stack([_mlp_np(jax.tree_util.tree_map(lambda a: np.asarray(a)[i], p), x)[:, 0] for i in range(k)])


def _policy_np(aparams, obs, key):
    out = _mlp_np(aparams["params"]["MLP_0"], obs)
    mean, log_std = np.split(out, 2, -1)
    log_std = np.clip(log_std, -5, 2)
    eps = np.asarray(jax.random.normal(key, mean.shape))
    u = mean + np.exp(log_std) * eps
    a = np.tanh(u)
    logp = (-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - a**2 + 1e-12)).sum(-1)
    return a, logp


def test_losses_match_numpy_reference():
    B, O, A = 5, 3, 2
    rng = np.random.default_rng(0)
    actor, critic = networks.Actor((8, 8), A), networks.Critic((8, 8))
    obs = rng.normal(size=(B, O)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(B, A)).astype(np.float32)
    ap = actor.init(jax.random.PRNGKey(0), obs)
    cp = critic.init(jax.random.PRNGKey(1), obs, act)
    ctp = critic.init(jax.random.PRNGKey(2), obs, act)
    ls = sac.make_losses(actor, critic, A)
    batch = Transition(obs=jnp.asarray(obs), action=jnp.asarray(act),
                       reward=jnp.asarray(rng.normal(size=B), jnp.float32),
                       next_obs=jnp.asarray(rng.normal(size=(B, O)), jnp.float32),
                       terminated=jnp.asarray([0, 1, 0, 0, 1], bool), truncated=jnp.zeros(B, bool),
                       t=jnp.zeros(B, jnp.int32), ret=jnp.zeros(B), s0=jnp.asarray(obs))
    alpha, gamma, key = 0.3, 0.9, jax.random.PRNGKey(7)
    # policy sample and log-prob (tanh change of variables)
    a_j, lp_j = ls.policy(ap, batch.obs, key)
    a_n, lp_n = _policy_np(ap, obs, key)
    np.testing.assert_allclose(a_j, a_n, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(lp_j, lp_n, rtol=1e-4, atol=1e-4)
    # clipped double-Q soft target
    y = np.asarray(ls.target(ctp, ap, alpha, batch, key, gamma))
    a2, lp2 = _policy_np(ap, np.asarray(batch.next_obs), key)
    q2 = _critic_np(ctp, np.asarray(batch.next_obs), a2).min(0)
    term = np.asarray(batch.terminated, np.float32)
    y_ref = np.asarray(batch.reward) + gamma * (1 - term) * (q2 - alpha * lp2)
    np.testing.assert_allclose(y, y_ref, rtol=1e-4, atol=1e-5)
    # weighted critic loss: sum_k mean_i w_i (Q_k - y)^2
    w = rng.uniform(0, 2, size=B).astype(np.float32)
    loss, (q, abs_td) = ls.critic(cp, batch.obs, batch.action, jnp.asarray(y), jnp.asarray(w))
    q_ref = _critic_np(cp, obs, act)
    np.testing.assert_allclose(q, q_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(loss), np.sum(np.mean(w * (q_ref - y) ** 2, axis=1)), rtol=1e-5)
    np.testing.assert_allclose(abs_td, np.abs(q_ref - y).mean(0), rtol=1e-5)
    # actor loss: mean(alpha log pi - min_k Q(s, a~pi))
    aloss, _ = ls.actor(ap, cp, alpha, batch.obs, key)
    qa = _critic_np(cp, obs, a_n).min(0)
    np.testing.assert_allclose(float(aloss), np.mean(alpha * lp_n - qa), rtol=1e-4, atol=1e-5)
    # temperature loss: -log_alpha * (log pi - |A|)
    la = jnp.asarray(np.log(alpha), jnp.float32)
    np.testing.assert_allclose(float(ls.alpha(la, lp_j)), -np.log(alpha) * np.mean(lp_n - A), rtol=1e-4)


def test_polyak_and_critic_ensemble_members_differ():
    critic = networks.Critic((4,))
    p = critic.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1, 1)))
    k = p["params"]["VmapQNet_0"]["MLP_0"]["Dense_0"]["kernel"]
    assert k.shape[0] == 2 and not np.allclose(k[0], k[1])
    import optax
    lr = sac.make_learner({"x": jnp.zeros(3)}, optax.sgd(1.0), True)
    lr = lr.replace(params={"x": jnp.ones(3)})
    np.testing.assert_allclose(sac.polyak(lr, 0.25).target["x"], 0.25 * np.ones(3))


def test_flat_adam_matches_per_leaf_adam():
    # Adam over raveled parameters is the same maths as per-leaf Adam: after
    # one FoDA learn step (every network updated) the params agree to rounding.
    from experiments import bench
    from foda_jax import train
    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for
    from foda_jax.layout import Layout

    base = Config(env="pendulum", method="foda", hidden=(16, 16), batch_size=16, buffer_size=512,
                  fast_size=64, warmup_steps=0)
    hyper, out = hyper_for("foda", 10.0, 5.0, "paper"), []
    for flat in (False, True):
        ag = build(base, layout=Layout(flat_adam=flat))
        st0 = train.init_state(ag, jax.random.PRNGKey(0), hyper)
        st0 = st0.replace(replay=bench.fill_replay(st0.replay, jax.random.PRNGKey(1), 200))
        out.append(jax.jit(lambda s, ag=ag: train.learn(ag, s, s.env.t)[0])(st0))
    leaves = lambda st, name: jax.tree_util.tree_leaves(getattr(st, name).params)  # noqa: E731
    for name in ("actor", "critic", "disc", "value"):
        moved = max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(leaves(out[0], name), leaves(st0, name)))
        assert moved > 1e-5, name  # the step changed the params
        for x, y in zip(leaves(out[0], name), leaves(out[1], name)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-7, err_msg=name)


def test_bf16_matmuls_keep_float32_state_and_track_float32():
    # matmul_dtype="bfloat16": the dense layers compute in bf16, but every
    # parameter, optimiser state and metric stays float32, and one FoDA learn
    # step lands close to the float32 one (bf16 keeps 8 mantissa bits).
    import dataclasses

    from experiments import bench
    from foda_jax import train
    from foda_jax.agent import build
    from foda_jax.config import Config, ConfigError, hyper_for

    base = Config(env="pendulum", method="foda", hidden=(32, 32), batch_size=32, buffer_size=512,
                  fast_size=64, warmup_steps=0)
    hyper, out, metrics = hyper_for("foda", 10.0, 5.0, "paper"), [], []
    for dt in ("float32", "bfloat16"):
        ag = build(dataclasses.replace(base, matmul_dtype=dt))
        st0 = train.init_state(ag, jax.random.PRNGKey(0), hyper)
        st0 = st0.replace(replay=bench.fill_replay(st0.replay, jax.random.PRNGKey(1), 200))
        st, m = jax.jit(lambda s, ag=ag: train.learn(ag, s, s.env.t))(st0)
        out.append(st)
        metrics.append(m)
    for leaf in jax.tree_util.tree_leaves(out[1]):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == jnp.float32
    for k in ("critic_loss", "actor_loss", "v_loss", "disc_loss"):
        a, b = float(metrics[0][k]), float(metrics[1][k])
        assert np.isfinite(b) and abs(a - b) <= 0.05 * abs(a) + 1e-3, (k, a, b)
    leaves = lambda st, name: jax.tree_util.tree_leaves(getattr(st, name).params)  # noqa: E731
    for name in ("actor", "critic", "disc", "value"):
        for x, y in zip(leaves(out[0], name), leaves(out[1], name)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=2e-3, err_msg=name)
    # the bf16 forward pass differs from float32 (so the option does something)
    net = networks.MLP((32,), 1, jnp.bfloat16)
    x = jax.random.normal(jax.random.PRNGKey(2), (8, 5))
    p = net.init(jax.random.PRNGKey(3), x)
    y16, y32 = net.apply(p, x), networks.MLP((32,), 1).apply(p, x)
    assert y16.dtype == jnp.float32 and float(jnp.max(jnp.abs(y16 - y32))) > 0
    np.testing.assert_allclose(np.asarray(y16), np.asarray(y32), rtol=0.05, atol=0.05)
    try:
        dataclasses.replace(base, matmul_dtype="float16").validate()
    except ConfigError as e:
        assert "matmul_dtype" in str(e)
    else:
        raise AssertionError("float16 accepted")


def test_the_actor_step_reads_the_critic_before_its_update():
    # _sac_step takes every gradient at the step's starting parameters: the actor's
    # new parameters are one Adam step on grad L_pi(actor, critic_before), not critic_after
    from experiments import bench
    from foda_jax import replay, train
    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for
    from foda_jax.train import learning

    ag = build(Config(env="pendulum", method="sac", hidden=(16, 16), batch_size=32, buffer_size=256, fast_size=32,
                      warmup_steps=0, num_envs=1))
    st = train.init_state(ag, jax.random.PRNGKey(0), hyper_for("sac"))
    st = st.replace(replay=bench.fill_replay(st.replay, jax.random.PRNGKey(1), 200))
    batch = replay.gather(st.replay, jnp.arange(32))
    keys = jax.random.split(jax.random.PRNGKey(3))
    step = jax.jit(lambda s: learning._sac_step(ag, s, batch, jnp.ones((32,)), keys)[0])
    for _ in range(3):  # Adam's first step is about lr * sign(g): give it a history first
        st = step(st)
    new = step(st)
    alpha = jnp.exp(st.log_alpha.params)

    @jax.jit
    def actor_after(critic_params):
        g = jax.grad(lambda a: ag.losses.actor(a, critic_params, alpha, batch.obs, keys[1])[0])(st.actor.params)
        return sac.apply_grads(st.actor, g, ag.actor_tx).params
    gap = lambda a, b: max(float(jnp.max(jnp.abs(x - y)))  # noqa: E731
                           for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    assert gap(new.actor.params, actor_after(st.critic.params)) < 1e-7
    # the critic really moved, so the test tells the two orders apart
    assert gap(new.actor.params, actor_after(new.critic.params)) > 1e-7
