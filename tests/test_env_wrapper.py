"""The shared env wrapper: true final obs, fresh resets, t / C_t / s0, term vs trunc."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import envs
from foda_jax.envs import builtin, wrapper
from foda_jax.envs.registry import UnknownEnvError


def _rollout(spec, key, actions):
    st = wrapper.reset(spec, key)
    out = []
    for a in actions:
        st, tr = wrapper.step(spec, st, jnp.asarray(a, jnp.float32))
        out.append((st, tr))
    return out


def test_scripted_episode_bookkeeping_and_termination():
    spec = builtin.pointmass()
    st0 = wrapper.reset(spec, jax.random.PRNGKey(3))
    x0 = np.asarray(st0.obs)
    # drive straight to the origin at full speed: terminates within ~15 steps
    st, rewards, trans = st0, [], []
    for _ in range(40):
        a = -np.asarray(st.obs) / max(np.linalg.norm(np.asarray(st.obs)) / 1.0, 1e-6)
        a = np.clip(a * 10, -1, 1) if np.linalg.norm(np.asarray(st.obs)) > 0.1 else a
        prev = st
        st, tr = wrapper.step(spec, st, jnp.asarray(a, jnp.float32))
        trans.append((prev, tr))
        rewards.append(float(tr.reward))
        if bool(tr.terminated):
            break
    prev, last = trans[-1]
    assert bool(last.terminated) and not bool(last.truncated)
    # t counts from 0, C_t includes this step's reward, s0 is the first obs
    for i, (_, tr) in enumerate(trans):
        assert int(tr.t) == i
        np.testing.assert_allclose(float(tr.ret), sum(rewards[: i + 1]), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(tr.s0), x0)
    # the true final observation is stored, not the reset one
    np.testing.assert_allclose(np.asarray(last.next_obs), np.asarray(prev.obs) + 0.1 * np.clip(
        np.asarray(last.action), -1, 1), atol=1e-6)
    assert np.linalg.norm(np.asarray(last.next_obs)) < 0.1
    # after the end, the state is a fresh episode
    assert int(st.t) == 0 and float(st.ret) == 0.0 and int(st.episodes) == 1
    np.testing.assert_allclose(np.asarray(st.s0), np.asarray(st.obs))
    assert not np.allclose(np.asarray(st.obs), np.asarray(last.next_obs))


def test_truncation_is_not_termination_and_resets_differ():
    spec = builtin.pendulum()
    step = jax.jit(lambda s, a: wrapper.step(spec, s, a))
    st = wrapper.reset(spec, jax.random.PRNGKey(0))
    starts = [np.asarray(st.obs)]
    zero = jnp.zeros((1,), jnp.float32)
    for ep in range(3):
        for i in range(spec.episode_length):
            st, tr = step(st, zero)
            assert not bool(tr.terminated)
            assert bool(tr.truncated) == (i == spec.episode_length - 1)
        starts.append(np.asarray(st.obs))
        assert int(st.t) == 0
    # every episode starts from a fresh random state (not a replayed one)
    for a in range(len(starts)):
        for b in range(a + 1, len(starts)):
            assert not np.allclose(starts[a], starts[b])


def test_batched_envs_differ_and_dtypes_are_stable():
    spec = builtin.pendulum()
    st = envs.batch_reset(spec, jax.random.PRNGKey(1), 4)
    st2, tr = envs.batch_step(spec, st, jnp.zeros((4, 1)))
    assert st.obs.shape == (4, 3) and tr.reward.shape == (4,)
    assert len({tuple(np.round(np.asarray(o), 5)) for o in st.obs}) == 4
    same = jax.tree_util.tree_map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), st, st2)
    assert all(jax.tree_util.tree_leaves(same))


def test_unknown_env_lists_valid_names():
    with pytest.raises(UnknownEnvError) as e:
        envs.make("nope")
    msg = str(e.value)
    assert "\n" not in msg and "pendulum" in msg and "cheetah-run" in msg and "humanoid" in msg


def _random_ends_spec():
    """pointmass with short random episodes: envs and runs end at different steps."""
    import dataclasses

    base = builtin.pointmass()

    def reset(key):
        inner, obs = base.reset(key)
        return (inner, jax.random.uniform(key, ())), obs

    def step(state, action):
        inner, obs, reward, _ = base.step(state[0], action)
        u = jax.random.uniform(jax.random.fold_in(jax.random.PRNGKey(0), jnp.int32(1e6 * state[1])), ())
        return (inner, u), obs, reward, u < 0.15

    return dataclasses.replace(base, name="random-ends", episode_length=7, reset=reset, step=step)


def test_batch_step_resets_only_when_needed_but_equals_vmapped_step():
    # batch_step computes resets behind a cond (over the runs too, via a psum
    # on the vmap's axis); the trajectories must equal vmap(step) bit for bit.
    spec = _random_ends_spec()
    runs, n, steps = 3, 4, 40
    keys = jax.random.split(jax.random.PRNGKey(1), runs)
    acts = jax.random.uniform(jax.random.PRNGKey(2), (steps, runs, n, spec.act_dim), minval=-1, maxval=1)
    start = jax.vmap(lambda k: wrapper.batch_reset(spec, k, n))(keys)

    def roll(step_fn):
        return jax.jit(lambda s: jax.lax.scan(lambda c, a: step_fn(c, a), s, acts))(start)

    ref = roll(jax.vmap(jax.vmap(lambda s, a: wrapper.step(spec, s, a))))
    plain = roll(jax.vmap(lambda s, a: wrapper.batch_step(spec, s, a)))
    named = roll(jax.vmap(lambda s, a: wrapper.batch_step(spec, s, a, "r"), axis_name="r"))
    ends = np.asarray(ref[1].terminated | ref[1].truncated)
    assert ends.any(axis=(1, 2)).sum() < steps and ends.sum() > 2 * runs  # some steps reset, some not
    assert np.asarray(ref[1].terminated).any() and np.asarray(ref[1].truncated).any()
    for other in (plain, named):
        for x, y in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(other)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_named_run_axis_makes_the_reset_a_real_branch():
    spec = builtin.pendulum()
    st = jax.vmap(lambda k: wrapper.batch_reset(spec, k, 2))(jax.random.split(jax.random.PRNGKey(0), 3))
    a = jnp.zeros((3, 2, 1))
    named = jax.make_jaxpr(jax.vmap(lambda s, a: wrapper.batch_step(spec, s, a, "r"), axis_name="r"))(st, a)
    plain = jax.make_jaxpr(jax.vmap(lambda s, a: wrapper.batch_step(spec, s, a)))(st, a)
    assert "cond[" in str(named) and "cond[" not in str(plain)  # batched predicate: cond became select
