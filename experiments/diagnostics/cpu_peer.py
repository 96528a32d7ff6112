"""Our SAC, our FoDA and Brax's SAC on Brax ``inverted_pendulum`` (MJX) in one process.

``python -m experiments.diagnostics.cpu_peer [--rounds R] [--iters N] [--methods sac,foda]
[--train-metrics mean] [--updates-per-step 1] [--xla-options none] [--paired] [--no-peer]``

The settings of the CPU comparison in docs/performance.md: 16 envs, one
gradient update per env step (16 per iteration of all envs), batch 256,
256x256 networks, a 200,000-transition buffer. Ours: the scan loop's
learning-phase chunk (``Programs.chunk_of(n, "learning")``, one run, vmapped
as in training) of ``--iters`` iterations, after one warm-up-only chunk;
each method's chunk is compiled once, then the methods' chunks are called in
turn ``--rounds`` times (interleaved, so a load change on a shared machine
hits every method alike) and the median and the range of env-steps/s are
printed. Brax: ``brax.training.agents.sac.train`` with the bench's
single-device shim (``experiments.bench.bench_peer``), run between the first
and second halves of our rounds; its per-epoch ``training/sps`` after the
first (compiling) epoch. ``--train-metrics mean,last`` times each method's chunk with both
``Layout.train_metrics`` (the iteration's metrics averaged over its 16
updates, or its last update's only); ``--updates-per-step 1,0`` times each
with one gradient update per env step and with none (the env step, acting
and the buffer insert alone: what the chunk spends besides its learner);
``--xla-options`` times each compiled with XLA compiler options
(``none;NAME=VALUE,NAME=VALUE;...``, each ``;``-separated entry one variant,
``none`` the default compile).
``--paired`` calls each of our chunks once after each of Brax's timed
epochs instead (from Brax's progress callback, outside its timing), so a
drift of the machine's speed hits both sides of every pair alike, and
prints every pair's ratio ours / Brax with their median and range.
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import statistics
import time
from typing import Callable, Dict, List, Optional

import jax

from experiments import bench
from foda_jax.agent import build
from foda_jax.config import TRAIN_METRICS, Config, hyper_for
from foda_jax.layout import Layout
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers

ENV, NUM_ENVS, BATCH, BUFFER, HIDDEN = "inverted_pendulum", 16, 256, 200_000, (256, 256)



class _CompiledWith(Programs):
    """:class:`Programs` of one device whose programs compile with XLA ``compiler_options``."""

    def __init__(self, agent, chunk_iters, compiler_options):
        super().__init__(agent, chunk_iters, eval_episodes=1)
        self.compiler_options = compiler_options

    def _jit(self, fn, donate=False, local=False):
        return jax.jit(fn, donate_argnums=0 if donate else (), compiler_options=self.compiler_options)


def xla_variants(text: str) -> Dict[str, Optional[dict]]:
    """``--xla-options``' variants: {entry: compiler options or None}; ValueError (one line) if malformed.

    ``"none;xla_cpu_multi_thread_eigen=false"`` -> ``{"none": None,
    "xla_cpu_multi_thread_eigen=false": {"xla_cpu_multi_thread_eigen": False}}``
    (true/false become bools, integers ints, anything else stays a string). An option XLA
    does not know, or a value it rejects, is a ValueError too.
    """
    out: Dict[str, Optional[dict]] = {}
    for entry in [e.strip() for e in text.split(";") if e.strip()]:
        if entry == "none":
            out[entry] = None
            continue
        opts = {}
        for pair in entry.split(","):
            name, eq, value = pair.partition("=")
            if not eq or not name.strip():
                raise ValueError(f"--xla-options: expected NAME=VALUE, got {pair!r}")
            v = value.strip()
            opts[name.strip()] = {"true": True, "false": False}.get(v.lower(), int(v) if v.lstrip("-").isdigit() else v)
        out[entry] = opts
    if not out:
        raise ValueError("--xla-options: no variant given")
    for entry, opts in out.items():
        if opts is not None:
            try:  # XLA knows its option names only at compile time: try them on a tiny program
                jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
            except Exception as e:  # noqa: BLE001 (jaxlib's error types differ between versions)
                raise ValueError(f"--xla-options {entry!r}: {str(e).splitlines()[0]}") from None
    return out


def our_chunk(method: str, iters: int, spec=None, train_metrics: str = "mean",
              compiler_options: Optional[dict] = None, updates_per_step: float = 1.0):
    """(learning chunk, state after the warm-up chunk, spec) for ``method`` at the comparison's settings;
    ``updates_per_step``: gradient updates per env step (0: none);
    ``compiler_options``: XLA options every program compiles with (None: the default compile)."""
    cfg = Config(env=ENV, method=method, num_envs=NUM_ENVS, updates_per_step=updates_per_step,
                 warmup_steps=NUM_ENVS * iters,
                 batch_size=BATCH, buffer_size=BUFFER, hidden=HIDDEN)
    agent = build(cfg, spec, Layout(train_metrics=train_metrics))
    progs = Programs(agent, iters, eval_episodes=1) if compiler_options is None else \
        _CompiledWith(agent, iters, compiler_options)
    state = progs.init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for(method)]))
    state = jax.block_until_ready(progs.chunk_of(iters, "warmup")(state))[0]
    chunk = progs.chunk_of(iters, "learning")
    state = jax.block_until_ready(chunk(state))[0]  # compiles
    return chunk, state, agent.spec


def time_ours(progs: Dict[str, list], iters: int, rounds: int, rates: Dict[str, List[float]]) -> None:
    """``rounds`` interleaved timed calls of every method's chunk; env-steps/s appended to ``rates``."""
    for _ in range(rounds):
        for m, entry in progs.items():
            t0 = time.perf_counter()
            entry[1] = jax.block_until_ready(entry[0](entry[1]))[0]
            rates[m].append(iters * NUM_ENVS / (time.perf_counter() - t0))


def peer_rates(epochs: int, steps_per_epoch: int, after_epoch: Optional[Callable[[], None]] = None) -> List[float]:
    """Brax SAC's env-steps/s of each timed epoch at the comparison's settings; ``after_epoch`` as in
    :func:`experiments.bench.bench_peer` (run after every epoch, the compiling one included)."""
    sz = dataclasses.replace(bench.FULL, peer_env=ENV, peer_envs=NUM_ENVS, peer_steps_per_epoch=steps_per_epoch,
                             peer_epochs=epochs + 1, batch=BATCH, buffer=BUFFER, e2e_hidden=HIDDEN)
    row = bench.bench_peer(sz, epochs, after_epoch)
    per_epoch = steps_per_epoch * NUM_ENVS
    return [per_epoch / t for t in row["times_s"]]


def time_paired(progs: Dict[str, list], iters: int, epochs: int, steps_per_epoch: int,
                rates: Dict[str, List[float]]) -> List[float]:
    """Brax's epochs with one call of each of our chunks after each timed one (``--paired``).

    Returns Brax's per-epoch rates; ``rates[m][k]`` is then the call that ran
    right after Brax's k-th timed epoch, so the two can be compared pair by
    pair. After the compiling epoch nothing is timed.
    """
    seen = [0]

    def after_epoch():
        seen[0] += 1
        if seen[0] > 1:
            time_ours(progs, iters, 1, rates)
    return peer_rates(epochs, steps_per_epoch, after_epoch)


def paired_line(name: str, ours: List[float], peer: List[float]) -> str:
    """'name / brax sac, paired = median (min-max, n pairs; ours faster in k): r1 r2 ...', the
    per-pair ratios ours / Brax in the order they ran."""
    r = [a / b for a, b in zip(ours, peer)]
    return (f"{name} / brax sac, paired = {statistics.median(r):.2f} "
            f"(range {min(r):.2f}-{max(r):.2f}, {len(r)} pairs; ours faster in {sum(x > 1 for x in r)}): "
            + " ".join(f"{x:.3f}" for x in r))


def line(name: str, xs: List[float]) -> str:
    """'name: median (min-max, n calls)'."""
    return f"{name:10s} {statistics.median(xs):7.1f} env-steps/s  (range {min(xs):.1f}-{max(xs):.1f}, {len(xs)} calls)"


def _parser() -> argparse.ArgumentParser:
    """The command line of :func:`main`."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.cpu_peer", description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=6, help="timed calls of each of our chunks (interleaved)")
    p.add_argument("--iters", type=int, default=32, help="iterations (16 env steps, 16 updates) per chunk")
    p.add_argument("--methods", default="sac,foda", help="our methods, comma separated")
    p.add_argument("--peer-epochs", type=int, default=4, help="Brax's timed epochs (one more compiles)")
    p.add_argument("--peer-steps", type=int, default=32, help="Brax training steps (16 env steps each) per epoch")
    p.add_argument("--train-metrics", default="mean",
                   help="Layout.train_metrics of our chunks, comma separated: mean, last")
    p.add_argument("--updates-per-step", default="1",
                   help="gradient updates per env step of our chunks, comma separated numbers >= 0 "
                        "(0: the env step, acting and the buffer insert alone)")
    p.add_argument("--xla-options", default="none",
                   help="XLA compiler options of our chunks: ';'-separated variants, each 'none' or "
                        "NAME=VALUE[,NAME=VALUE]")
    p.add_argument("--paired", action="store_true",
                   help="call each of our chunks once after each of Brax's timed epochs (--rounds is then "
                        "ignored) and print every pair's ratio ours / Brax with their median")
    p.add_argument("--no-peer", action="store_true", help="skip Brax")
    return p


def _variants(p: argparse.ArgumentParser, args) -> List[dict]:
    """The chunks to time, one dict per variant: method ``m``, train metrics
    ``t``, updates per env step ``u``, XLA entry ``x`` (of ``options``) and its printed
    ``name``; a usage error (exit 2) for a bad list."""
    if args.rounds < 1 or args.iters < 1 or args.peer_epochs < 1 or args.peer_steps < 1:
        p.error("--rounds, --iters, --peer-epochs and --peer-steps must be >= 1")
    if args.paired and args.no_peer:
        p.error("--paired needs Brax: drop --no-peer")
    metric_modes = [t for t in args.train_metrics.split(",") if t]
    if not metric_modes or any(t not in TRAIN_METRICS for t in metric_modes):
        p.error(f"--train-metrics: a comma-separated list of {', '.join(TRAIN_METRICS)}, got {args.train_metrics!r}")
    try:
        ratios = [float(u) for u in args.updates_per_step.split(",") if u.strip()]
    except ValueError:
        ratios = []
    if not ratios or any(not u >= 0 for u in ratios):
        p.error(f"--updates-per-step: a comma-separated list of numbers >= 0, got {args.updates_per_step!r}")
    try:
        options = xla_variants(args.xla_options)
    except ValueError as e:
        p.error(str(e))
    return [dict(m=m, t=t, u=u, x=x, options=options,
                 name=" ".join([m] + ([t] if metric_modes != ["mean"] else [])
                               + ([f"ups={u:g}"] if ratios != [1.0] else [])
                               + ([x] if list(options) != ["none"] else [])))
            for m, t, u, x in itertools.product([m for m in args.methods.split(",") if m],
                                                metric_modes, ratios, options)]


def main(argv=None) -> int:
    """Print the three env-steps/s (median and range) of one run."""
    p = _parser()
    args = p.parse_args(argv)
    progs, spec = {}, None
    for v in _variants(p, args):
        chunk, state, spec = our_chunk(v["m"], args.iters, spec, v["t"], v["options"][v["x"]], v["u"])
        progs[v["name"]] = [chunk, state]
    methods = list(progs)
    rates = {m: [] for m in methods}
    if args.paired:
        peer = time_paired(progs, args.iters, args.peer_epochs, args.peer_steps, rates)
    else:
        time_ours(progs, args.iters, (args.rounds + 1) // 2, rates)
        peer = [] if args.no_peer else peer_rates(args.peer_epochs, args.peer_steps)
        time_ours(progs, args.iters, args.rounds // 2, rates)
    print(f"{jax.devices()[0].device_kind}; {ENV} (mjx), {NUM_ENVS} envs, 1 update per env step, "
          f"batch {BATCH}, {'x'.join(map(str, HIDDEN))}, buffer {BUFFER}")
    for m in methods:
        print(line(f"ours {m}", rates[m]))
    if peer:
        print(line("brax sac", peer))
        for m in methods:
            print(f"ours {m} / brax sac = {statistics.median(rates[m]) / statistics.median(peer):.2f}")
            if args.paired:
                print(paired_line(f"ours {m}", rates[m], peer))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
