"""Merged forwards (``Config.merge_rows``, ``networks.dense_rows``): the same outputs and gradients
as separate forwards, against hand-computed arrays and against the unmerged learner."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import networks, train
from foda_jax.agent import build
from foda_jax.config import Config, hyper_for


def _leaves_gap(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_dense_rows_takes_parameter_gradients_from_the_first_rows_only():
    x = np.arange(12, dtype=np.float32).reshape(4, 3) / 10
    k = np.array([[1.0, -1.0], [0.5, 2.0], [-0.25, 0.0]], np.float32)
    b = np.array([0.1, -0.2], np.float32)
    c = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]], np.float32)  # the output's cotangent
    y = networks.dense_rows(jnp.asarray(x), jnp.asarray(k), jnp.asarray(b), 2)
    np.testing.assert_allclose(np.asarray(y), x @ k + b, rtol=1e-6)
    gx, gk, gb = jax.grad(lambda x, k, b: jnp.sum(c * networks.dense_rows(x, k, b, 2)), (0, 1, 2))(x, k, b)
    np.testing.assert_allclose(np.asarray(gk), x[:2].T @ c[:2], rtol=1e-6)  # rows 2, 3 left out
    np.testing.assert_allclose(np.asarray(gb), c[:2].sum(0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(gx), c @ k.T, rtol=1e-6)  # every row's input gradient


MODULES = [(networks.Actor((8, 8), 2), 1), (networks.Critic((8, 8)), 2),
           (networks.Critic((8, 8), apart=True), 2), (networks.StateNet((8, 8)), 1)]


@pytest.mark.parametrize("module, n_inputs", MODULES, ids=["actor", "critic", "critic-apart", "value"])
def test_grad_rows_modules_share_parameters_outputs_and_first_row_gradients(module, n_inputs):
    inputs = (jax.random.normal(jax.random.PRNGKey(1), (10, 3)),
              jax.random.uniform(jax.random.PRNGKey(2), (10, 2), minval=-1, maxval=1))[:n_inputs]
    rows = module.clone(grad_rows=4)
    params = module.init(jax.random.PRNGKey(0), *inputs)
    assert jax.tree_util.tree_structure(rows.init(jax.random.PRNGKey(0), *inputs)) == jax.tree_util.tree_structure(params)
    assert _leaves_gap(rows.init(jax.random.PRNGKey(0), *inputs), params) == 0.0  # nn.Dense's init draws

    def split(out):  # the row axis is the last of the critic's [K, rows] and the first otherwise
        out = out[0] if isinstance(out, tuple) else out
        return (out[..., :4], out[..., 4:]) if out.ndim == 2 and out.shape[0] == 2 and n_inputs == 2 else (out[:4], out[4:])

    def both(p, m, xs):  # a loss on the first rows plus another on the rest
        first, rest = split(m.apply(p, *xs))
        return jnp.sum(jnp.sin(first)) + jnp.sum(rest ** 2)

    def first_only(p, m, xs):
        return jnp.sum(jnp.sin(split(m.apply(p, *xs))[0]))

    assert _leaves_gap(rows.apply(params, *inputs), module.apply(params, *inputs)) < 1e-6
    assert _leaves_gap(jax.grad(both)(params, rows, inputs), jax.grad(first_only)(params, module, inputs)) < 1e-5
    assert _leaves_gap(jax.grad(both, 2)(params, rows, inputs), jax.grad(both, 2)(params, module, inputs)) < 1e-5
    assert _leaves_gap(jax.grad(both)(params, module, inputs), jax.grad(first_only)(params, module, inputs)) > 1e-3


def test_row_dense_refuses_inputs_with_more_than_one_row_axis():
    with pytest.raises(ValueError, match="rows, in"):
        networks.MLP((4,), 1, grad_rows=2).init(jax.random.PRNGKey(0), jnp.zeros((2, 3, 5)))


def _one_update(method, merge, critics_apart, dtype="float32"):
    cfg = Config(env="pendulum", method=method, hidden=(16, 16), batch_size=32, buffer_size=256, fast_size=32,
                 warmup_steps=0, num_envs=1, critics_apart=critics_apart, merge_rows=merge, matmul_dtype=dtype,
                 learners=frozenset({"disc", "value", "remert"}) if method == "foda" else None)
    from experiments import bench

    ag = build(cfg)
    st = train.init_state(ag, jax.random.PRNGKey(0), hyper_for(method))
    st = st.replace(replay=bench.fill_replay(st.replay, jax.random.PRNGKey(1), 200))
    step = jax.jit(lambda s: train.learn(ag, s, jnp.zeros((1,), jnp.int32)))
    for _ in range(3):
        st, m = step(st)
    return st, m


@pytest.mark.parametrize("method, critics_apart", [("sac", False), ("foda", False), ("foda", True)])
def test_merged_rows_learn_as_the_separate_forwards(method, critics_apart):
    (a, ma), (b, mb) = (_one_update(method, merge, critics_apart) for merge in (False, True))
    for name in ("actor", "critic", "log_alpha", "disc", "value"):
        if getattr(a, name) is not None:
            assert _leaves_gap(getattr(a, name), getattr(b, name)) < 2e-5, name
    assert set(ma) == set(mb)
    for k in ma:
        np.testing.assert_allclose(np.asarray(mb[k]), np.asarray(ma[k]), rtol=1e-4, atol=1e-5, err_msg=k)
    # the test tells a wrong gradient apart: the updates moved every network
    fresh = train.init_state(build(Config(env="pendulum", method=method, hidden=(16, 16), batch_size=32,
                                          buffer_size=256, fast_size=32, warmup_steps=0, num_envs=1,
                                          critics_apart=critics_apart)), jax.random.PRNGKey(0), hyper_for(method))
    assert _leaves_gap(a.actor.params, fresh.actor.params) > 1e-4 and _leaves_gap(a.critic.params, fresh.critic.params) > 1e-4


def test_merged_rows_in_bf16_stay_at_bf16_rounding():
    (a, _), (b, _) = (_one_update("foda", merge, False, "bfloat16") for merge in (False, True))
    assert _leaves_gap(a.critic.params, b.critic.params) < 1e-2 and _leaves_gap(a.actor.params, b.actor.params) < 1e-2
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(b.critic.params))


def test_the_merged_update_has_fewer_matmuls():
    def dots(merge):
        cfg = Config(env="pendulum", method="foda", hidden=(16, 16), batch_size=32, buffer_size=256, fast_size=32,
                     warmup_steps=0, num_envs=1, critics_apart=False, merge_rows=merge,
                     learners=frozenset({"disc", "value", "remert"}))
        ag = build(cfg)
        st = train.init_state(ag, jax.random.PRNGKey(0), hyper_for("foda"))
        text = jax.jit(lambda s: train.learn(ag, s, jnp.zeros((1,), jnp.int32))).lower(st).as_text()
        return text.count("dot_general")
    assert dots(True) < dots(False)
