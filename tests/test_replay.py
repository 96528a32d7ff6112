"""Ring buffer against a plain Python model: wraparound, recent-K window, h."""
import jax
import jax.numpy as jnp
import numpy as np

from foda_jax import replay
from foda_jax.envs.wrapper import Transition


def _batch(n, step, done_mask, ts):
    """A batch of n transitions whose obs encode (step, env) for identification."""
    obs = jnp.asarray([[step, e] for e in range(n)], jnp.float32)
    z = jnp.zeros((n,), jnp.float32)
    return Transition(obs=obs, action=jnp.zeros((n, 1)), reward=z, next_obs=obs,
                      terminated=jnp.asarray(done_mask, bool), truncated=jnp.zeros((n,), bool),
                      t=jnp.asarray(ts, jnp.int32), ret=z, s0=obs)


def _example():
    return Transition(obs=jnp.zeros((2,)), action=jnp.zeros((1,)), reward=jnp.zeros(()),
                      next_obs=jnp.zeros((2,)), terminated=jnp.zeros((), bool),
                      truncated=jnp.zeros((), bool), t=jnp.zeros((), jnp.int32),
                      ret=jnp.zeros(()), s0=jnp.zeros((2,)))


def test_wraparound_recent_window_and_steps_to_end():
    n_env, cap, max_len = 3, 12, 10
    rng = np.random.default_rng(0)
    rs = replay.init(_example(), cap)
    model = []  # python list of dicts in insertion order: step, env, t, episode id
    t = [0] * n_env
    ep = [0] * n_env
    lengths = {}  # (env, ep) -> final length
    add = jax.jit(lambda s, b: replay.close_episodes(replay.add(s, b), b, max_len))
    for step in range(17):
        done = [bool(rng.random() < 0.3) for _ in range(n_env)]
        rs = add(rs, _batch(n_env, step, done, t))
        for e in range(n_env):
            model.append(dict(step=step, env=e, t=t[e], ep=ep[e]))
            if done[e]:
                lengths[(e, ep[e])] = t[e] + 1
                t[e], ep[e] = 0, ep[e] + 1
            else:
                t[e] += 1
        held = model[-cap:]
        # contents: slot of insertion i is i % cap
        for i, row in enumerate(model[-cap:], start=max(0, len(model) - cap)):
            assert np.asarray(rs.data.obs[i % cap]).tolist() == [row["step"], row["env"]]
        # steps_to_end against the python model
        idx = jnp.asarray([i % cap for i in range(max(0, len(model) - cap), len(model))])
        h = np.asarray(replay.steps_to_end(rs, idx, jnp.asarray(t)))
        for row, hv in zip(held, h):
            L = lengths.get((row["env"], row["ep"]))
            want = L - 1 - row["t"] if L is not None else t[row["env"]] - 1 - row["t"]
            assert hv == want, (step, row, hv, want)
    # samplers never return unwritten slots and the recent window is right
    key = jax.random.PRNGKey(0)
    fresh = replay.init(_example(), cap)
    fresh = replay.add(fresh, _batch(n_env, 0, [False] * 3, [0] * 3))
    idx = np.asarray(replay.sample(fresh, key, 500))
    assert set(idx.tolist()) == {0, 1, 2}
    k = 5
    rec = np.asarray(replay.sample_recent(rs, key, 2000, k))
    assert set(rec.tolist()) == {(len(model) - 1 - j) % cap for j in range(k)}
    allidx = np.asarray(replay.sample(rs, key, 4000))
    assert set(allidx.tolist()) == set(range(cap))


def test_add_is_a_scatter_not_a_copy_of_the_buffer():
    rs = replay.init(_example(), 1200)
    b = _batch(3, 0, [False] * 3, [0] * 3)
    jaxpr = str(jax.make_jaxpr(replay.add)(rs, b))
    assert "scatter" in jaxpr and "concatenate" not in jaxpr


def test_nbytes_counts_every_field():
    ex = _example()
    per = 4 * (2 + 1 + 1 + 2 + 1 + 2) + 1 + 1 + 4 + 12  # floats, bools, t, slot metadata
    assert replay.nbytes(ex, 10) == 10 * per
