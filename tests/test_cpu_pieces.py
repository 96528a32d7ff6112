"""experiments.diagnostics.cpu_pieces: Brax's SAC step built from its public pieces, at a tiny size."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from experiments.diagnostics import cpu_pieces


def test_brax_step_updates_every_part_and_its_target_follows_by_polyak():
    sgd, carry = cpu_pieces.brax_sac_step(4, 1, hidden=(8, 8))
    rows = cpu_pieces.brax_transitions(64, 4, 1, jax.random.PRNGKey(1))
    (s1, key1), _ = jax.jit(sgd)(carry, rows)
    s0 = carry[0]
    assert not np.array_equal(np.asarray(key1), np.asarray(carry[1]))  # a fresh key each update
    for name in ("pp", "qp", "la"):  # alpha, critic and actor all stepped
        moved = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))), s0[name], s1[name])
        assert max(jax.tree_util.tree_leaves(moved)) > 0.0, name
    want = jax.tree_util.tree_map(lambda t, q: 0.995 * t + 0.005 * q, s0["tq"], s1["qp"])
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(s1["tq"])):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-6, atol=1e-7)


def test_brax_step_fits_a_fixed_batch():
    """Repeated updates on one batch lower Brax's own critic loss on it."""
    from brax.training.agents.sac import losses as sac_losses
    from brax.training.agents.sac import networks as sac_networks

    sgd, carry = cpu_pieces.brax_sac_step(4, 1, hidden=(8, 8))
    rows = cpu_pieces.brax_transitions(64, 4, 1, jax.random.PRNGKey(1))
    net = sac_networks.make_sac_networks(4, 1, hidden_layer_sizes=(8, 8))
    critic_loss = sac_losses.make_losses(net, 1.0, 0.99, 1)[1]

    def loss(s):
        return float(critic_loss(s["qp"], s["pp"], None, s["tq"], jnp.exp(s["la"]), rows, jax.random.PRNGKey(2)))
    run = jax.jit(lambda c: jax.lax.scan(lambda c, _: sgd(c, rows), c, None, length=300)[0])
    after = run(carry)
    assert loss(after[0]) < 0.8 * loss(carry[0])


def test_gemm_floor_is_sixteen_matmuls_per_update_and_stays_finite():
    run, w = cpu_pieces.gemm_floor(3, hidden=16, rows=8)
    rows = (jnp.ones((8, 16)), jnp.ones((8, 16)))
    hlo = jax.jit(lambda w: cpu_pieces.gemm_update(w, rows)[0]).lower(w).as_text()
    assert hlo.count("dot_general") == 16
    out = run(w)
    for name in ("q", "qt", "pi", "b"):
        assert np.all(np.isfinite(np.asarray(out[name]))), name
        assert not np.allclose(np.asarray(out[name]), np.asarray(w[name])), name  # every weight moves
