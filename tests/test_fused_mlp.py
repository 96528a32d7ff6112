"""The fused MLP kernel (Pallas, interpret mode on the CPU) against its pure-JAX twin and NumPy."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import fused_mlp, networks


def _layers(key, n_in, hidden, n_out):
    ks = jax.random.split(key, 6)
    sizes = ((n_in, hidden), (hidden, hidden), (hidden, n_out))
    return [(jax.random.normal(ks[2 * i], s) / np.sqrt(s[0]), 0.1 * jax.random.normal(ks[2 * i + 1], s[1:]))
            for i, s in enumerate(sizes)]


def _numpy_mlp(layers, x):
    h = np.asarray(x, np.float64)
    for i, (w, b) in enumerate(layers):
        h = h @ np.asarray(w, np.float64) + np.asarray(b, np.float64)
        h = np.maximum(h, 0.0) if i < 2 else h
    return h


def test_forward_and_gradients_match_the_twin_and_numpy():
    layers = _layers(jax.random.PRNGKey(0), 7, 32, 3)  # in and out padded to 16 inside
    x = jax.random.normal(jax.random.PRNGKey(1), (48, 7))
    fused = lambda lay, x: fused_mlp.mlp(lay, x, tile=16, chunk=16, interpret=True)  # noqa: E731
    y = fused(layers, x)
    assert y.shape == (48, 3) and y.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(y), _numpy_mlp(layers, x), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(y), np.asarray(fused_mlp.mlp_reference(layers, x)), rtol=1e-5, atol=1e-5)
    loss = lambda f: lambda lay, x: jnp.sum(jnp.sin(f(lay, x)))  # noqa: E731
    g1 = jax.grad(loss(fused), argnums=(0, 1))(layers, x)
    g0 = jax.grad(loss(fused_mlp.mlp_reference), argnums=(0, 1))(layers, x)
    assert jax.tree_util.tree_structure(g1[0]) == jax.tree_util.tree_structure(layers)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g0)):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4)


def test_vmapped_over_runs_each_run_its_own_layers():
    layers = [_layers(jax.random.PRNGKey(i), 5, 16, 1) for i in range(3)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *layers)
    x = jax.random.normal(jax.random.PRNGKey(9), (3, 32, 5))
    y = jax.vmap(lambda lay, x: fused_mlp.mlp(lay, x, tile=16, chunk=16, interpret=True))(stacked, x)
    for r in range(3):
        np.testing.assert_allclose(np.asarray(y[r]), _numpy_mlp(layers[r], x[r]), rtol=1e-4, atol=1e-4)
    assert float(jnp.max(jnp.abs(y[0] - y[1]))) > 1e-3


def test_shapes_it_cannot_take_are_refused():
    layers = _layers(jax.random.PRNGKey(0), 4, 32, 1)
    with pytest.raises(ValueError, match="rows"):
        fused_mlp.mlp(layers, jnp.ones((40, 4)), tile=16, chunk=16, interpret=True)
    with pytest.raises(ValueError, match="two hidden layers"):
        fused_mlp.mlp(layers[:2], jnp.ones((32, 4)), tile=16, chunk=16, interpret=True)
    assert not fused_mlp.fits((32, 32), jnp.float32, jnp.ones((40, 4)))  # 40 rows: not a tile multiple
    assert not fused_mlp.fits((64, 64), jnp.bfloat16, jnp.ones((64, 4)))
    assert not fused_mlp.fits((64, 32), jnp.float32, jnp.ones((64, 4)))
    assert fused_mlp.fits((64, 64), jnp.float32, jnp.ones((2, 32, 4)))


def test_fused_networks_have_the_same_parameters_and_function():
    obs, act = jnp.ones((2, 64, 5)) * 0.3, jnp.ones((2, 64, 2)) * -0.2
    for plain, fused in ((networks.Critic((64, 64)), networks.Critic((64, 64), fused=True)),
                         (networks.Actor((64, 64), 2), networks.Actor((64, 64), 2, fused=True))):
        args = (obs, act) if isinstance(plain, networks.Critic) else (obs,)
        p0 = plain.init(jax.random.PRNGKey(0), *args)
        p1 = fused.init(jax.random.PRNGKey(0), *args)
        assert jax.tree_util.tree_structure(p0) == jax.tree_util.tree_structure(p1)
        for a, b in zip(jax.tree_util.tree_leaves(p0), jax.tree_util.tree_leaves(p1)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree_util.tree_leaves(plain.apply(p0, *args)),
                        jax.tree_util.tree_leaves(fused.apply(p0, *args))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)
    # a row count the kernel cannot tile falls back to the dense layers (acting on 3 envs)
    net = networks.Actor((64, 64), 2, fused=True)
    p = net.init(jax.random.PRNGKey(0), obs[0, :3])
    np.testing.assert_allclose(np.asarray(net.apply(p, obs[0, :3])[0]),
                               np.asarray(networks.Actor((64, 64), 2).apply(p, obs[0, :3])[0]), rtol=1e-6)


def test_a_fused_foda_learn_step_matches_the_plain_one():
    from experiments import bench
    from foda_jax import train
    from foda_jax.agent import build
    from foda_jax.config import Config, hyper_for

    base = Config(env="pendulum", method="foda", hidden=(64, 64), batch_size=64, buffer_size=512,
                  fast_size=64, warmup_steps=0)
    hyper, out = hyper_for("foda", 10.0, 5.0, "paper"), []
    for fu in (False, True):
        ag = build(dataclasses.replace(base, fused_mlp=fu))
        st0 = train.init_state(ag, jax.random.PRNGKey(0), hyper)
        st0 = st0.replace(replay=bench.fill_replay(st0.replay, jax.random.PRNGKey(1), 200))
        out.append(jax.jit(lambda s, ag=ag: train.learn(ag, s, s.env.t))(st0))
    (s0, m0), (s1, m1) = out
    for k in ("critic_loss", "actor_loss", "v_loss", "disc_loss"):
        np.testing.assert_allclose(float(m1[k]), float(m0[k]), rtol=1e-4, atol=1e-5, err_msg=k)
    for name in ("actor", "critic", "disc", "value"):
        for a, b in zip(jax.tree_util.tree_leaves(getattr(s0, name).params),
                        jax.tree_util.tree_leaves(getattr(s1, name).params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-5, err_msg=name)
