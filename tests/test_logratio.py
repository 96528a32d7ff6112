"""foda-lr's prefix log-ratio against NumPy references: the segmented prefix sum
(episode starts, ring wrap and truncation), the tanh-Gaussian log-prob of stored
actions, a whole-buffer refresh with 2 envs, the refresh schedule under the run
vmap, f = 1 exactly (foda-lr = lfiw) when pi_old == pi_new, and a CLI run."""
import csv
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import tiny
from foda_jax import cli, networks, replay, train
from foda_jax.agent import build
from foda_jax.config import Config, ConfigError, hyper_for
from foda_jax.envs.wrapper import Transition
from foda_jax.experimental import foda_lr, logratio


def test_segmented_cumsum_restarts_at_every_start_flag():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0], np.float32)
    start = np.array([True, False, False, True, False, True, True])
    # by hand: 1, 1+2, 1+2+3 | 4, 4+5 | 6 | 7
    want = np.array([1, 3, 6, 4, 9, 6, 7], np.float32)
    got = np.asarray(logratio.segmented_cumsum(jnp.asarray(x), jnp.asarray(start)))
    np.testing.assert_array_equal(got, want)
    # columns are independent streams
    x2 = np.stack([x, 10 * x], 1)
    s2 = np.stack([start, np.array([True, False, True, False, False, False, True])], 1)
    got2 = np.asarray(logratio.segmented_cumsum(jnp.asarray(x2), jnp.asarray(s2)))
    np.testing.assert_array_equal(got2[:, 0], want)
    np.testing.assert_array_equal(got2[:, 1], [10, 30, 30, 70, 120, 180, 70])


def test_segmented_cumsum_keeps_float32_precision_on_a_long_stream():
    """Small terms after a large segment: an associative scan keeps them; a
    global cumsum minus the segment start would lose them to rounding."""
    n = 200_000
    x = np.full(n, 1e-3, np.float32)
    x[: n // 2] = 1e3
    start = np.zeros(n, bool)
    start[0] = start[n // 2] = True
    got = np.asarray(jax.jit(logratio.segmented_cumsum)(jnp.asarray(x), jnp.asarray(start)))  # as in a program
    want = np.cumsum(x[n // 2:].astype(np.float64))
    np.testing.assert_allclose(got[n // 2:], want, rtol=1e-4)


def test_buffer_prefix_sums_by_hand_with_wrap_and_truncation():
    # capacity 8, 2 envs: 4 rounds (rows); 6 rounds inserted, so rounds 2..5 are
    # held, at rows 2, 3, 0, 1 (pos = 12 % 8 = 4: row 2 is the oldest)
    x = np.array([1, 10, 2, 20, 3, 30, 4, 40], np.float32)  # slot = row * 2 + env
    # stored t: env 0 rounds 2..5 = 5, 6, 0, 1 (an episode start in round 4)
    #           env 1 rounds 2..5 = 3, 4, 5, 0
    t = np.array([0, 5, 1, 0, 5, 3, 6, 4], np.int32)
    got = np.asarray(logratio.buffer_prefix_sums(jnp.asarray(x), jnp.asarray(t),
                                                 jnp.int32(4), jnp.int32(12), 2))
    # env 0 in round order: slots 4, 6, 0, 2 -> x 3, 4, 1, 2; round 2 is truncated (its
    # episode began before the oldest stored round), round 4 starts an episode
    # -> 3, 7, 1, 3.  env 1: slots 5, 7, 1, 3 -> 30, 40, 10, 20 -> 30, 70, 80, 20
    want = np.zeros(8, np.float32)
    want[[4, 6, 0, 2]] = [3, 7, 1, 3]
    want[[5, 7, 1, 3]] = [30, 70, 80, 20]
    np.testing.assert_array_equal(got, want)


def test_buffer_prefix_sums_leave_unwritten_slots_at_zero():
    x = np.arange(1, 9, dtype=np.float32)
    t = np.array([0, 0, 1, 1, 2, 2, 9, 9], np.int32)
    got = np.asarray(logratio.buffer_prefix_sums(jnp.asarray(x), jnp.asarray(t),
                                                 jnp.int32(6), jnp.int32(6), 2))
    np.testing.assert_array_equal(got, [1, 2, 4, 6, 9, 12, 0, 0])


def _np_action_log_prob(mean, log_std, a):
    """Density of a = tanh(u), u ~ N(mean, std): N(atanh a) / prod(1 - a^2)."""
    a = np.clip(a.astype(np.float64), -1 + networks.ATANH_EPS, 1 - networks.ATANH_EPS)
    u = 0.5 * np.log((1 + a) / (1 - a))
    std = np.exp(log_std)
    log_n = -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    return np.sum(log_n - np.log(1 - a**2), -1)


def test_action_log_prob_matches_numpy_and_the_sampler():
    rng = np.random.default_rng(0)
    mean = rng.normal(size=(64, 3)).astype(np.float32)
    log_std = rng.uniform(-2, 0.5, size=(64, 3)).astype(np.float32)
    a = rng.uniform(-0.999, 0.999, size=(64, 3)).astype(np.float32)
    a[0] = [1.0, -1.0, 0.0]  # stored actions on the boundary are clipped, not inf
    got = np.asarray(networks.action_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(a)))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[1:], _np_action_log_prob(mean, log_std, a)[1:], rtol=1e-4, atol=1e-3)
    # the sampler's own log-prob of its samples (moderate means: tanh stays invertible in float32)
    act, logp = networks.sample_action(jnp.asarray(mean) * 0.3, jnp.asarray(log_std) - 1, jax.random.PRNGKey(1))
    back = networks.action_log_prob(jnp.asarray(mean) * 0.3, jnp.asarray(log_std) - 1, act)
    np.testing.assert_allclose(np.asarray(back), np.asarray(logp), rtol=1e-3, atol=1e-2)


def _np_actor(params, obs):
    """NumPy forward of networks.Actor: ReLU MLP, then split into (mean, clipped log_std)."""
    layers = params["params"]["MLP_0"]
    x = obs.astype(np.float64)
    names = sorted(layers, key=lambda n: int(n.split("_")[1]))
    for i, n in enumerate(names):
        x = x @ np.asarray(layers[n]["kernel"], np.float64) + np.asarray(layers[n]["bias"], np.float64)
        if i < len(names) - 1:
            x = np.maximum(x, 0)
    mean, log_std = np.split(x, 2, -1)
    return mean, np.clip(log_std, networks.LOG_STD_MIN, networks.LOG_STD_MAX)


def _hand_filled_buffer(cap, rounds, rng, obs_dim=3, act_dim=2):
    """A 2-env buffer after ``rounds`` insertions of random (s, a) and episodes of random lengths."""
    rs = replay.init(Transition(np.zeros(obs_dim, np.float32), np.zeros(act_dim, np.float32), np.float32(0),
                                np.zeros(obs_dim, np.float32), False, False, np.int32(0), np.float32(0),
                                np.zeros(obs_dim, np.float32)), cap, log_ratio=True)
    t = np.zeros(2, np.int32)
    for _ in range(rounds):
        obs = rng.normal(size=(2, obs_dim)).astype(np.float32)
        act = rng.uniform(-1, 1, size=(2, act_dim)).astype(np.float32)
        done = rng.uniform(size=2) < 0.25
        z = np.zeros(2, np.float32)
        tr = Transition(obs, act, z, obs, np.zeros(2, bool), done, t.copy(), z, obs)
        rs = replay.add(rs, jax.tree_util.tree_map(jnp.asarray, tr))
        t = np.where(done, 0, t + 1).astype(np.int32)
    return rs


def _np_refresh(new, old, rs, num_envs):
    """L per slot by a plain loop over each env's stream in insertion order."""
    d = jax.tree_util.tree_map(np.asarray, rs.data)
    cap, count = d.t.shape[0], int(rs.count)
    x = _np_action_log_prob(*_np_actor(new, d.obs), d.action) - _np_action_log_prob(*_np_actor(old, d.obs), d.action)
    out = np.zeros(cap)
    first_round = max(0, count // num_envs - cap // num_envs)
    for e in range(num_envs):
        total = 0.0
        for n in range(first_round, count // num_envs):
            slot = (n * num_envs + e) % cap
            total = x[slot] if (d.t[slot] == 0 or n == first_round) else total + x[slot]
            out[slot] = total
    return out


@pytest.mark.parametrize("rounds", [7, 23])  # not full / wrapped twice
def test_refresh_equals_a_numpy_loop_over_each_envs_stream(rounds):
    rng = np.random.default_rng(rounds)
    actor = networks.Actor((8, 8), 2)
    old = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    new = actor.init(jax.random.PRNGKey(1), jnp.zeros((1, 3)))
    rs = _hand_filled_buffer(20, rounds, rng)
    got = np.asarray(logratio.refresh(actor, new, old, rs, 2, block=6).log_ratio)  # 6: blocks + a remainder
    np.testing.assert_allclose(got, _np_refresh(new, old, rs, 2), rtol=1e-4, atol=1e-4)
    if rounds > 10:
        assert np.all(got != 0)  # full buffer: every slot has an L
    else:
        assert np.all(got[2 * rounds:] == 0) and np.any(got[: 2 * rounds] != 0)
    # new insertions start at L = 0 until the next refresh
    added = replay.add(logratio.refresh(actor, new, old, rs, 2, block=6),
                       jax.tree_util.tree_map(lambda a: a[:2], rs.data))
    slots = (np.asarray(rs.pos) + np.arange(2)) % 20
    np.testing.assert_array_equal(np.asarray(added.log_ratio)[slots], 0.0)


def _learning_state(cfg, iters, seed=0):
    ag = build(cfg)
    st = train.init_state(ag, jax.random.PRNGKey(seed), hyper_for("foda-lr"))
    st, _ = jax.jit(train.make_chunk(ag, iters))(st)
    return ag, st


def test_no_policy_change_gives_f_one_and_the_lfiw_weights_exactly():
    cfg = tiny(method="foda-lr", warmup_steps=50, lr_refresh_steps=40)
    ag, st = _learning_state(cfg, 130)
    assert float(jnp.max(jnp.abs(st.replay.log_ratio))) > 0  # a refresh after learning moved pi
    # refresh right after a snapshot: pi_old == pi_new (each piece jitted, as in a program)
    log_ratio, snap = jax.jit(lambda s: foda_lr.refresh_log_ratio(ag, s))(st.replace(actor_old=st.actor.params))
    weights = jax.jit(lambda s, b, i, t, k: train.compute_weights(ag, s, b, i, t, k))
    np.testing.assert_array_equal(np.asarray(log_ratio), 0.0)
    st0 = st.replace(replay=st.replay.replace(log_ratio=log_ratio))
    idx = replay.sample(st0.replay, jax.random.PRNGKey(3), cfg.batch_size)
    batch, key = replay.gather(st0.replay, idx), jax.random.PRNGKey(4)
    w_lr, m = weights(st0, batch, idx, st0.env.t, key)
    w_lfiw, _ = weights(st0.replace(hyper=hyper_for("lfiw")), batch, idx, st0.env.t, key)
    np.testing.assert_array_equal(np.asarray(w_lr), np.asarray(w_lfiw))
    assert float(m["lr_f_below1"]) == 0.0 and float(m["lr_f_median"]) == 1.0
    # with the stored (nonzero) L, w = omega * max(0, 1 + L[idx])
    w_nz, _ = weights(st, batch, idx, st.env.t, key)
    f = np.maximum(0.0, 1.0 + np.asarray(st.replay.log_ratio)[np.asarray(idx)])
    np.testing.assert_allclose(np.asarray(w_nz), np.asarray(w_lfiw) * f, rtol=1e-6)
    lr_off = st.replace(hyper=hyper_for("foda-lr", lr_on=0.0))
    np.testing.assert_array_equal(np.asarray(weights(lr_off, batch, idx, st.env.t, key)[0]),
                                  np.asarray(w_lfiw))


def _same(tree_a, tree_b) -> bool:
    return all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda x, y: bool(jnp.all(x == y)), tree_a, tree_b)))


@pytest.mark.parametrize("gap", [1, 40])
def test_snapshot_and_refresh_run_on_due_iterations_under_the_run_vmap(gap):
    """lr_refresh_steps 40, warm-up 50: the refresh at iteration 40 is skipped (warm-up), the one at
    80 measures the change since the snapshot at 80 - gap (gap 40: since the start, no earlier
    refresh); the run-vmapped chunk (real branches) does exactly that in every run."""
    cfg = tiny(method="foda-lr", learners=frozenset({"disc", "logratio"}), warmup_steps=50,
               lr_refresh_steps=40, lr_gap_steps=gap)
    ag = build(cfg)
    hypers = jax.tree_util.tree_map(lambda *x: jnp.stack(x), hyper_for("foda-lr"), hyper_for("lfiw"))
    st = jax.vmap(lambda k, h: train.init_state(ag, k, h))(jax.random.split(jax.random.PRNGKey(0), 2), hypers)
    # one compiled program per chunk length (the gap-1 run calls chunk(1) twice, the gap-40 run chunk(40))
    chunk = functools.cache(lambda n: jax.jit(jax.vmap(train.make_chunk(ag, n, train.RUN_AXIS),
                                                       axis_name=train.RUN_AXIS)))
    init_actor = st.actor.params
    snap_state, _ = chunk(80 - gap)(st)  # iterations 0 .. 79 - gap
    st80, _ = chunk(gap)(snap_state)  # .. 79: the snapshot at 80 - gap, no refresh yet
    assert _same(st80.actor_old, snap_state.actor.params if gap < 40 else init_actor)
    np.testing.assert_array_equal(np.asarray(st80.replay.log_ratio), 0.0)
    st81, _ = chunk(1)(st80)  # iteration 80: insert, refresh, learn
    assert _same(st81.actor_old, st80.actor.params)
    for r in range(2):  # each run's L is its own refresh, on the buffer after the insert
        run = lambda tree: jax.tree_util.tree_map(lambda a: a[r], tree)  # noqa: E731
        want = logratio.refresh(ag.actor, run(st80.actor.params), run(st80.actor_old), run(st81.replay),
                                cfg.num_envs, cfg.lr_block).log_ratio
        np.testing.assert_array_equal(np.asarray(st81.replay.log_ratio[r]), np.asarray(want))
        assert float(jnp.max(jnp.abs(want))) > 0


def test_config_refuses_bad_refresh_settings():
    with pytest.raises(ConfigError, match="lr_refresh_steps must be positive"):
        Config(method="foda-lr", lr_refresh_steps=0).validate()
    with pytest.raises(ConfigError, match="lr_gap_steps 200 exceeds lr_refresh_steps 100"):
        Config(method="foda-lr", lr_refresh_steps=100, lr_gap_steps=200).validate()


def test_cli_runs_sac_and_foda_lr_in_one_program(tmp_path):
    run_dir = tmp_path / "run"
    argv = ["--env", "pendulum", "--method", "sac,foda-lr", "--steps", "400", "--hidden", "16,16",
            "--batch-size", "16", "--buffer-size", "1000", "--fast-size", "100", "--warmup", "100",
            "--chunk-steps", "100", "--eval-every", "200", "--eval-episodes", "2", "--lr-refresh-steps", "100",
            "--no-progress", "--run-dir", str(run_dir)]
    assert cli.main(argv) == 0
    with open(run_dir / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["method"] for r in rows} == {"sac", "foda-lr"}
    last = [r for r in rows if int(r["env_steps"]) == 400]
    assert len(last) == 2 and all(np.isfinite(float(r["eval_return"])) for r in last)
    lr_run = [r for r in last if r["method"] == "foda-lr"][0]
    assert 0.0 <= float(lr_run["lr_f_below1"]) <= 1.0 and np.isfinite(float(lr_run["lr_f_t_corr"]))
    sac_run = [r for r in last if r["method"] == "sac"][0]  # its run group computes no log-ratio factor
    assert np.isnan(float(sac_run["lr_f_below1"]))
    assert float(lr_run["lr_L_absmean"]) > 0  # refreshes after warm-up gave nonzero L
