"""The CPU comparison's pieces, ours against Brax's, interleaved in one process.

``python -m experiments.diagnostics.cpu_pieces [--rounds R] [--iters N]``

At the settings of ``experiments.diagnostics.cpu_peer`` (inverted_pendulum's dims, obs 4
and act 1; 256x256; batch 256; 16 updates per iteration; 200,000-slot
buffer of random transitions) it times, ``--iters`` iterations per call:

* ``brax learner``: Brax's SAC step built from its public pieces
  (``brax.training.agents.sac.losses.make_losses``,
  ``brax.training.gradients.gradient_update_fn``, optax Adam): one sample of
  16 x 256 rows per iteration, then a scan of 16 alpha, critic, actor and
  Polyak updates, as its trainer runs them;
* ``ours learner``: ``train.learn_many`` (16 updates, learning phase) in a scan;
* ``brax learner again``: a second compile of Brax's learner, timed as the
  others: its ratio to the first is the comparison's noise floor;
* ``ours chunk`` and ``ours chunk run-vmap``: the scan loop's learning-only
  chunk of one run (env step, insert, 16 updates) without and through the
  run vmap (``bench.vmapped_chunk``);
* ``ours env`` and ``brax env``: 16 envs stepped with zero actions, our
  wrapper's ``batch_step`` and Brax's training-wrapped ``env.step``;
* ``gemms alone``: one SAC update's 16 hidden-layer matmuls (256 rows,
  256x256; the forward, weight-gradient and input-gradient forms, in the
  update's dependency pattern) with only the adds that consume them
  (:func:`gemm_floor`): a ceiling for both learners, which do these
  matmuls and more.

The pieces are called in turn, every other round in reverse order (so no
piece always follows the same one). Prints the median and range of each
one's rate and its median ratio to Brax's learner (updates/s; env rows:
env-steps/s).
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import optax

from experiments import bench
from experiments.diagnostics import cpu_peer
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import Config, hyper_for
from foda_jax.envs import wrapper

OBS, ACT, UPDATES = 4, 1, cpu_peer.NUM_ENVS


def brax_sac_step(obs_dim: int, act_dim: int, hidden=cpu_peer.HIDDEN):
    """(sgd(carry, rows) -> (carry, None), carry): one Brax SAC update (alpha, critic, actor
    and Polyak, as its trainer runs them) built from its public pieces, on ``rows`` (a Brax
    ``Transition`` of one batch); carry = (networks' and optimisers' state, key)."""
    from brax.training import gradients
    from brax.training.agents.sac import losses as sac_losses
    from brax.training.agents.sac import networks as sac_networks

    net = sac_networks.make_sac_networks(obs_dim, act_dim, hidden_layer_sizes=tuple(hidden))
    alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(net, 1.0, 0.99, act_dim)
    opt = optax.adam(3e-4)
    alpha_up, critic_up, actor_up = (gradients.gradient_update_fn(f, opt, pmap_axis_name=None)
                                     for f in (alpha_loss, critic_loss, actor_loss))
    key = jax.random.PRNGKey(0)
    pp, qp = net.policy_network.init(key), net.q_network.init(key)
    la = jnp.zeros(())
    params = dict(pp=pp, qp=qp, tq=qp, la=la, po=opt.init(pp), qo=opt.init(qp), ao=opt.init(la))

    def sgd(carry, t):
        s, key = carry
        key, ka, kc, kp = jax.random.split(key, 4)
        _, la, ao = alpha_up(s["la"], s["pp"], None, t, ka, optimizer_state=s["ao"])
        alpha = jnp.exp(s["la"])
        _, qp, qo = critic_up(s["qp"], s["pp"], None, s["tq"], alpha, t, kc, optimizer_state=s["qo"])
        _, pp, po = actor_up(s["pp"], None, s["qp"], alpha, t, kp, optimizer_state=s["po"])
        tq = jax.tree_util.tree_map(lambda x, y: x * 0.995 + y * 0.005, s["tq"], qp)
        return (dict(pp=pp, qp=qp, tq=tq, la=la, po=po, qo=qo, ao=ao), key), None
    return sgd, (params, key)


def brax_transitions(n: int, obs_dim: int, act_dim: int, key):
    """A Brax ``Transition`` of ``n`` random rows (the replay data of Brax's pieces)."""
    from brax.training.types import Transition
    ks = jax.random.split(key, 4)
    return Transition(observation=jax.random.normal(ks[0], (n, obs_dim)),
                      action=jax.random.uniform(ks[1], (n, act_dim)), reward=jax.random.normal(ks[2], (n,)),
                      discount=jnp.ones((n,)), next_observation=jax.random.normal(ks[3], (n, obs_dim)),
                      extras={"state_extras": {"truncation": jnp.zeros((n,))}, "policy_extras": {}})


def brax_learner(iters: int):
    """(jitted run(carry) -> carry, carry): ``iters`` iterations of Brax's SAC step."""
    sgd, carry = brax_sac_step(OBS, ACT)
    n = cpu_peer.BUFFER
    buf = brax_transitions(n, OBS, ACT, carry[1])

    def iteration(carry, _):
        s, key = carry
        key, k = jax.random.split(key)
        idx = jax.random.randint(k, (UPDATES * cpu_peer.BATCH,), 0, n)
        rows = jax.tree_util.tree_map(lambda x: x[idx].reshape((UPDATES, cpu_peer.BATCH) + x.shape[1:]), buf)
        return jax.lax.scan(sgd, (s, key), rows)[0], None

    return jax.jit(lambda c: jax.lax.scan(iteration, c, None, length=iters)[0]), carry


def our_learner(iters: int):
    """(jitted run(state) -> state, state): ``iters`` x ``train.learn_many`` on a filled buffer."""
    cfg = Config(env="synthetic", method="sac", hidden=cpu_peer.HIDDEN, batch_size=cpu_peer.BATCH,
                 buffer_size=cpu_peer.BUFFER, num_envs=cpu_peer.NUM_ENVS, warmup_steps=0)
    agent = build(cfg, bench.synthetic_spec(OBS, ACT, 1000))
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    st = train.init_state(agent, k1, hyper_for("sac"))
    st = st.replace(replay=bench.fill_replay(st.replay, k2, 1000))

    def run(s):
        body = lambda s, _: (train.learn_many(agent, s, s.env.t, None, "learning")[0], None)  # noqa: E731
        return jax.lax.scan(body, s, None, length=iters)[0]
    return jax.jit(run, donate_argnums=0), jax.tree_util.tree_map(lambda x: x.copy(), st)  # no shared buffers


def env_steppers(iters: int, spec):
    """((ours, state), (brax, state)): jitted scans of ``iters`` zero-action steps of 16 envs."""
    from brax import envs as brax_envs

    n = cpu_peer.NUM_ENVS
    zeros = jnp.zeros((n, ACT))

    def ours(es):
        return jax.lax.scan(lambda e, _: (wrapper.batch_step(spec, e, zeros)[0], None), es, None, length=iters)[0]
    env = brax_envs.training.wrap(brax_envs.get_environment(cpu_peer.ENV, backend="mjx"), episode_length=1000)

    def theirs(s):
        return jax.lax.scan(lambda s, _: (env.step(s, zeros), None), s, None, length=iters)[0]
    return ((jax.jit(ours), wrapper.batch_reset(spec, jax.random.PRNGKey(0), n)),
            (jax.jit(theirs), jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))))


def gemm_update(w, rows):
    """One SAC update's 16 hidden-layer matmuls: weights ``w`` -> (new weights, None).

    ``rows`` = (h, h_next): the update's [B, H] hidden activations of (s, a) and of s' (the
    sampled batch after the first layer); ``w["q"]``, ``w["qt"]`` [2, H, H] are the critics'
    and their targets' hidden layers, ``w["pi"]`` [H, H] the actor's, ``w["b"]`` [H] stands in
    for the first layers' parameters. Critic side: the actor on s' (1), the two target critics
    on it (2), the two critics on (s, a) (2), each critic's weight and input gradients (4).
    Actor side: the actor on s (1), both critics on its action (2) and their input gradients
    (2), the actor's weight and input gradients (2). The adds, the Polyak step and the row
    sums that consume the input gradients stand in for the losses' elementwise work.
    """
    h, hn = rows
    a_next = hn @ w["pi"]
    dz = [h @ w["q"][i] - a_next @ w["qt"][i] for i in range(2)]  # critic fwd minus target fwd
    dw_q = jnp.stack([h.T @ dz[i] for i in range(2)])
    dh = dz[0] @ w["q"][0].T + dz[1] @ w["q"][1].T
    p = h @ w["pi"]
    z = (p @ w["q"][0]) @ w["q"][0].T + (p @ w["q"][1]) @ w["q"][1].T  # the actor loss through each critic
    dw_pi, dp = h.T @ z, z @ w["pi"].T
    lr = 1e-6
    q = w["q"] - lr * dw_q
    return dict(q=q, qt=0.995 * w["qt"] + 0.005 * q, pi=w["pi"] - lr * dw_pi,
                b=w["b"] - lr * (dh.sum(0) + dp.sum(0))), None


def gemm_floor(iters: int, hidden: int = 256, rows: int = cpu_peer.BATCH):
    """(jitted run(w) -> w, w): ``iters`` iterations of 16 x :func:`gemm_update` on fixed random
    rows (the learners' 16 sampled batches, without the gather)."""
    ks = jax.random.split(jax.random.PRNGKey(3), 5)
    scale = hidden ** -0.5
    w = dict(q=jax.random.normal(ks[0], (2, hidden, hidden)) * scale,
             qt=jax.random.normal(ks[1], (2, hidden, hidden)) * scale,
             pi=jax.random.normal(ks[2], (hidden, hidden)) * scale, b=jnp.zeros((hidden,)))
    batches = tuple(jax.random.normal(k, (UPDATES, rows, hidden)) for k in ks[3:])

    def iteration(w, _):
        return jax.lax.scan(gemm_update, w, batches)[0], None
    return jax.jit(lambda w: jax.lax.scan(iteration, w, None, length=iters)[0]), w


def main(argv=None) -> int:
    """Time every piece, interleaved; print rates and ratios to Brax's learner."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.cpu_pieces", description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=7, help="timed calls of each piece (interleaved)")
    p.add_argument("--iters", type=int, default=8, help="iterations (16 updates or 16 env steps) per call")
    args = p.parse_args(argv)
    if args.rounds < 1 or args.iters < 1:
        p.error("--rounds and --iters must be >= 1")
    chunk, cstate, spec = cpu_peer.our_chunk("sac", args.iters)
    vstate = jax.tree_util.tree_map(lambda x: x.copy(), cstate)
    cfg = Config(env=cpu_peer.ENV, method="sac", num_envs=cpu_peer.NUM_ENVS, warmup_steps=0,
                 batch_size=cpu_peer.BATCH, buffer_size=cpu_peer.BUFFER, hidden=cpu_peer.HIDDEN)
    vchunk = bench.vmapped_chunk(build(cfg, spec), args.iters)
    first = lambda f: lambda s: f(s)[0]  # noqa: E731  (drop the metrics)
    pieces = {"brax learner": brax_learner(args.iters), "ours learner": our_learner(args.iters),
              "brax learner again": brax_learner(args.iters),  # a control: Brax's against itself
              "ours chunk": (first(chunk), cstate), "ours chunk run-vmap": (first(vchunk), vstate)}
    (oe, os_), (be, bs) = env_steppers(args.iters, spec)
    pieces.update({"ours env": (oe, os_), "brax env": (be, bs), "gemms alone": gemm_floor(args.iters)})
    state = {k: jax.block_until_ready(f(s)) for k, (f, s) in pieces.items()}  # compiles
    times = {k: [] for k in pieces}
    for r in range(args.rounds):
        for k in (list(pieces) if r % 2 == 0 else list(pieces)[::-1]):  # every other round reversed
            f = pieces[k][0]
            t0 = time.perf_counter()
            state[k] = jax.block_until_ready(f(state[k]))
            times[k].append(time.perf_counter() - t0)
    work = args.iters * UPDATES
    for k, ts in times.items():
        rates = [work / t for t in ts]
        ratio = statistics.median([b / t for b, t in zip(times["brax learner"], ts)])
        unit = "env-steps/s" if k.endswith("env") else "updates/s"
        print(f"{k:20s} {statistics.median(rates):9.1f} {unit:11s} (range {min(rates):.1f}-{max(rates):.1f}; "
              f"vs brax learner {ratio:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
