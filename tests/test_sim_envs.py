"""Integration smoke tests of the simulator families (CPU, small, skipped if a package is missing).

Each jittable family is built through the registry and stepped through the
shared wrapper (``batch_reset`` / ``batch_step``) with 2 envs under jit.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foda_jax import envs


def _avals(tree):
    """(shape, dtype, weak_type) of every leaf: equal avals mean no recompile."""
    return [(jax.tree_util.keystr(path), tuple(x.shape), str(x.dtype),
             bool(getattr(x, "weak_type", False)))
            for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


def _roll(spec, n_steps, action, seed=0):
    """Reset 2 envs and step them ``n_steps`` times with a fixed action; return all transitions."""
    reset = jax.jit(functools.partial(envs.batch_reset, spec), static_argnums=1)
    step = jax.jit(functools.partial(envs.batch_step, spec))
    state = reset(jax.random.PRNGKey(seed), 2)
    first_avals = _avals(state)
    assert state.obs.shape == (2, spec.obs_dim) and state.obs.dtype == jnp.float32
    assert not np.allclose(state.obs[0], state.obs[1]), "the 2 envs started identically"
    acts = jnp.broadcast_to(jnp.asarray(action, jnp.float32), (2, spec.act_dim))
    states, transitions = [state], []
    for _ in range(n_steps):
        state, trans = step(state, acts)
        assert _avals(state) == first_avals, "state avals changed after a step (recompiles)"
        states.append(state)
        transitions.append(trans)
    return states, transitions


def _check_transitions(spec, transitions):
    """Shapes, dtypes and finiteness of the wrapper's transitions."""
    for tr in transitions:
        assert tr.obs.shape == tr.next_obs.shape == (2, spec.obs_dim)
        assert tr.obs.dtype == tr.next_obs.dtype == jnp.float32
        assert tr.reward.shape == (2,) and tr.reward.dtype == jnp.float32
        assert tr.terminated.dtype == tr.truncated.dtype == jnp.bool_
        assert np.all(np.isfinite(tr.reward)) and np.all(np.isfinite(tr.next_obs))


def test_brax_inverted_pendulum_mjx():
    """Brax inverted_pendulum (mjx): steps, terminates when the pole falls, auto-resets."""
    pytest.importorskip("brax")
    spec = envs.make("inverted_pendulum", backend="mjx")
    assert (spec.family, spec.obs_dim, spec.act_dim, spec.episode_length) == ("brax", 4, 1, 1000)
    # Full push on the cart: the pole passes 0.2 rad within a few dozen steps.
    states, transitions = _roll(spec, 60, 1.0)
    _check_transitions(spec, transitions)
    assert np.allclose(transitions[0].reward, 1.0)
    term = np.stack([np.asarray(tr.terminated) for tr in transitions])  # [T, 2]
    assert term.any(axis=0).all(), "the pole never fell"
    k = int(np.argmax(term[:, 0]))  # first termination of env 0
    after = states[k + 1]
    assert int(after.t[0]) == 0 and int(after.episodes[0]) == 1
    assert not np.allclose(after.obs[0], transitions[k].next_obs[0])  # reset obs != final obs
    assert abs(float(np.asarray(transitions[k].next_obs[0])[1])) > 0.2  # true final obs kept
    assert not np.asarray(transitions[k].truncated).any()


def test_brax_humanoid_constructs():
    """Brax humanoid (mjx) builds with the expected sizes (not stepped: slow to compile)."""
    pytest.importorskip("brax")
    spec = envs.make("humanoid")
    assert (spec.family, spec.act_dim, spec.episode_length) == ("brax", 17, 1000)
    assert spec.obs_dim > 0


def test_playground_cartpole_balance():
    """Playground CartpoleBalance (impl=jax): steps through the wrapper under jit."""
    pytest.importorskip("mujoco_playground")
    spec = envs.make("cartpole-balance")
    assert (spec.family, spec.obs_dim, spec.act_dim, spec.episode_length) == ("playground", 5, 1, 1000)
    _, transitions = _roll(spec, 5, 0.0)
    _check_transitions(spec, transitions)
    assert not any(np.asarray(tr.terminated).any() for tr in transitions)
    assert np.all(np.asarray(transitions[-1].t) == 4)


def test_traced_once_traces_the_simulator_once_for_several_programs():
    """adapters.traced_once: two programs (a vmap, and a vmap inside a scan) trace the step once, and
    compute what the plain functions compute; the Playground and Brax specs are built with it."""
    from foda_jax.envs import adapters

    traces = []

    def step(x, a):
        traces.append(1)
        return jnp.sin(x) * a

    reset, jstep = adapters.traced_once(lambda k: k, step)
    x = jnp.arange(4.0)
    f = jax.jit(jax.vmap(lambda y: jstep(y, 1.5)))
    g = jax.jit(lambda c: jax.lax.scan(lambda c, _: (jax.vmap(lambda y: jstep(y, 0.5))(c), None), c, None,
                                       length=3)[0])
    np.testing.assert_allclose(f(x), np.sin(np.arange(4.0)) * 1.5, rtol=1e-6)
    np.testing.assert_allclose(g(x), jax.jit(lambda c: jnp.sin(jnp.sin(jnp.sin(c) * 0.5) * 0.5) * 0.5)(x), rtol=1e-6)
    assert len(traces) == 1, traces
    pytest.importorskip("mujoco_playground")
    spec = envs.make("cartpole-balance")
    assert hasattr(spec.step, "lower") and hasattr(spec.reset, "lower")


def test_playground_action_repeat_changes_limit():
    """action_repeat=k divides the agent-step limit (construction only)."""
    pytest.importorskip("mujoco_playground")
    spec = envs.make("cartpole-balance", action_repeat=4)
    assert spec.episode_length == 250


def test_metaworld_reach_host_vec_env():
    """HostVecEnv('reach'): success info, true final obs, truncation at 500 (MetaWorld's own limit)."""
    pytest.importorskip("metaworld")
    from foda_jax.envs.metaworld_env import TRANSITION_FIELDS, HostVecEnv

    env = HostVecEnv("reach", 2, seed=0)
    obs = env.reset()
    assert obs.shape == (2, env.obs_dim) == (2, 39) and obs.dtype == np.float32
    assert not np.allclose(obs[0], obs[1])
    first, total = obs.copy(), np.zeros(2, np.float64)
    rng = np.random.default_rng(0)
    for k in range(env.episode_length):
        prev = obs
        obs, tr = env.step(rng.uniform(-1, 1, (2, env.act_dim)))
        assert set(tr) == set(TRANSITION_FIELDS) | {"info"}
        assert tr["info"]["success"].shape == (2,) and tr["info"]["success"].dtype == bool
        assert np.array_equal(tr["obs"], prev) and np.all(tr["t"] == k)
        assert not tr["terminated"].any() and np.array_equal(tr["s0"], first)
        total += tr["reward"]
        if k < env.episode_length - 1:
            assert not tr["truncated"].any() and np.array_equal(tr["next_obs"], obs)
    assert tr["truncated"].all() and not tr["terminated"].any()
    assert not np.allclose(tr["next_obs"], obs)  # true final obs, not the reset obs
    assert np.all(env.t == 0) and np.all(env.episodes == 1) and np.array_equal(env.s0, obs)
    assert tr["reward"].dtype == tr["ret"].dtype == np.float32 and tr["t"].dtype == np.int32
    np.testing.assert_allclose(tr["ret"], total, rtol=1e-4)  # C_t = sum of the episode's rewards
    env.close()


def test_metaworld_spec_refuses_jit():
    """The host-family EnvSpec carries sizes but refuses to be traced."""
    pytest.importorskip("metaworld")
    spec = envs.make("reach")
    assert (spec.family, spec.obs_dim, spec.act_dim, spec.episode_length) == ("host", 39, 4, 500)
    with pytest.raises(RuntimeError, match="HostVecEnv"):
        jax.jit(spec.reset)(jax.random.PRNGKey(0))


def _hand_stepped_metaworld(name, num_envs, seed, episode_length, policy, steps):
    """The raw MetaWorld envs of HostVecEnv(name, num_envs, seed) stepped one by one, no vector env:
    per step (obs, reward, success, next_obs, truncated), each [num_envs, ...]."""
    import metaworld

    bench = metaworld.MT1(f"{name}-v3", seed=seed)
    tasks, raw = list(bench.train_tasks), [bench.train_classes[f"{name}-v3"]() for _ in range(num_envs)]
    rngs = [np.random.default_rng([seed, i]) for i in range(num_envs)]

    def reset(i):
        raw[i].set_task(tasks[int(rngs[i].integers(len(tasks)))])
        raw[i].seed(int(rngs[i].integers(2**31 - 1)))
        return np.asarray(raw[i].reset()[0], np.float32)

    for env in raw:
        env.max_path_length = episode_length
    obs, t, out = np.stack([reset(i) for i in range(num_envs)]), np.zeros(num_envs, int), []
    for _ in range(steps):
        action = np.clip(np.stack([policy.get_action(o) for o in obs]).astype(np.float32), -1, 1)
        step = [raw[i].step(action[i]) for i in range(num_envs)]
        next_obs = np.stack([np.asarray(s[0], np.float32) for s in step])
        t += 1
        row = (obs, np.array([s[1] for s in step], np.float32), np.array([s[4]["success"] > 0.5 for s in step]),
               next_obs, t >= episode_length)
        out.append(row)
        obs = np.stack([reset(i) if t[i] >= episode_length else next_obs[i] for i in range(num_envs)])
        t[t >= episode_length] = 0
    return out


def test_metaworld_vector_env_matches_the_raw_envs_across_episode_ends():
    """HostVecEnv (gymnasium SyncVectorEnv, same-step autoreset) == the raw envs stepped by hand, with
    MetaWorld's scripted reach policy: success also on an episode's last step (info["final_info"])."""
    pytest.importorskip("metaworld")
    import warnings

    from metaworld.policies import SawyerReachV3Policy

    from foda_jax.envs.metaworld_env import HostVecEnv

    warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
    policy, length, steps = SawyerReachV3Policy(), 60, 130
    expect = _hand_stepped_metaworld("reach", 2, 0, length, policy, steps)
    env = HostVecEnv("reach", 2, seed=0, episode_length=length)
    obs = env.reset()
    final_success = []
    for obs_want, reward, success, next_obs, truncated in expect:
        np.testing.assert_array_equal(obs, obs_want)
        obs, tr = env.step(np.stack([policy.get_action(o) for o in obs]))
        np.testing.assert_array_equal(tr["reward"], reward)
        np.testing.assert_array_equal(tr["info"]["success"], success)
        np.testing.assert_array_equal(tr["next_obs"], next_obs)
        np.testing.assert_array_equal(tr["truncated"], truncated)
        final_success.extend(success[truncated])
    assert any(final_success), "no episode succeeded on its last step: the final_info path went untested"
    assert np.all(env.episodes == 2)
    env.close()


def test_touching_object_equals_metaworlds_own():
    """Our array form of SawyerXYZEnv.touching_object == MetaWorld's loop, for every geom, over
    MetaWorld's scripted pick-place and stick-push policies (which grasp: True cases occur)."""
    pytest.importorskip("metaworld")
    import metaworld
    from metaworld.policies import SawyerPickPlaceV3Policy, SawyerStickPushV3Policy

    from foda_jax.envs.metaworld_env import touching_object

    for name, policy in (("pick-place-v3", SawyerPickPlaceV3Policy()), ("stick-push-v3", SawyerStickPushV3Policy())):
        bench = metaworld.MT1(name, seed=0)
        env = bench.train_classes[name]()
        env.set_task(bench.train_tasks[0])
        obs, _ = env.reset()
        touches = 0
        for _ in range(120):
            obs, *_ = env.step(np.clip(policy.get_action(obs), -1, 1))
            for gid in range(env.model.ngeom):
                ours = touching_object(env, gid)
                assert ours == type(env).touching_object(env, gid), (name, gid)
                touches += ours
        env.close()
        assert touches > 0, name  # the grasp happened, so the True branch was compared
