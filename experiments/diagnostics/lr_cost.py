"""What foda-lr's buffer refresh costs: chunk times of foda vs foda-lr, and one refresh alone.

``python -m experiments.diagnostics.lr_cost --env pendulum --rounds 9``

Builds the learning-phase chunk (``Programs.chunk_of(n, "learning")``, as
the scan loop runs it after warm-up) of each method on the same Config,
times them round-robin (``--rounds`` chunks each, so a load change on the
machine hits all alike) and prints each one's median chunk CPU time (this
process's, all threads: less sensitive than wall time to other load). The timed
chunks hold no refresh (they run with ``lr_refresh_steps`` beyond their
end: what is timed is foda-lr's per-update work, the refresh's untaken
branch included); the refresh is timed on its own
(``foda_lr.refresh_log_ratio`` jitted on the same state, median of
``--rounds``), and its share of a run at ``--refresh-steps`` is refresh time
/ (refresh interval x per-iteration time).
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax

from foda_jax.agent import build
from foda_jax.config import Config, hyper_for
from foda_jax.experimental import foda_lr
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers


def timed(fn, state, rounds: int):
    """(median CPU seconds of ``rounds`` calls of ``fn(state) -> (state, out)``, final state).

    CPU time of this process (every thread), not wall time: on a machine
    shared with other work it counts this program's compute alone.
    """
    times = []
    for _ in range(rounds):
        t0 = time.process_time()
        state, out = fn(state)
        jax.block_until_ready(out)
        times.append(time.process_time() - t0)
    return statistics.median(times), state


def main(argv=None) -> int:
    """Print the median chunk time per method, the refresh's time and its share of a run."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.lr_cost", description=__doc__.splitlines()[0])
    p.add_argument("--env", default="pendulum")
    p.add_argument("--methods", default="foda,foda-lr", help="comma list, timed round-robin")
    p.add_argument("--chunk-steps", type=int, default=1000)
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--hidden", default="64,64")
    p.add_argument("--refresh-steps", type=int, default=Config.lr_refresh_steps,
                   help="the refresh interval whose share is reported")
    args = p.parse_args(argv)
    base = Config(env=args.env, warmup_steps=0, buffer_size=args.buffer_size, fast_size=args.buffer_size // 100,
                  hidden=tuple(int(h) for h in args.hidden.split(",")), lr_refresh_steps=10**9)
    methods, progs, states = args.methods.split(","), {}, {}
    for m in methods:
        cfg = dataclasses.replace(base, method=m)
        progs[m] = Programs(build(cfg), args.chunk_steps, 1)
        st = progs[m].init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for(m)]))
        st, _ = progs[m].chunk_of(1, "learning")(st)  # step 0: the refresh (if any) is out of the way
        _, states[m] = timed(progs[m].chunk_of(args.chunk_steps, "learning"), st, 1)  # compiles
    times = {m: [] for m in methods}
    for _ in range(args.rounds):
        for m in methods:
            t, states[m] = timed(progs[m].chunk_of(args.chunk_steps, "learning"), states[m], 1)
            times[m].append(t)
    print(f"{args.env}, hidden {base.hidden}, batch {base.batch_size}, buffer {base.buffer_size}, "
          f"{jax.devices()[0].platform}, median of {args.rounds} chunks of {args.chunk_steps} iterations:")
    for m in methods:
        print(f"  {m}: {statistics.median(times[m]):.3f} CPU s per chunk "
              f"(range {min(times[m]):.3f}-{max(times[m]):.3f})")
    if "foda-lr" in methods:
        agent = progs["foda-lr"].agent
        refresh = jax.jit(jax.vmap(lambda s: foda_lr.refresh_log_ratio(agent, s)))
        timed(refresh, states["foda-lr"], 1)  # compiles
        t_ref, _ = timed(lambda s: (s, refresh(s)), states["foda-lr"], args.rounds)
        per_iter = statistics.median(times["foda-lr"]) / args.chunk_steps
        every = max(1, args.refresh_steps // base.num_envs)
        print(f"  one refresh: {t_ref:.3f} CPU s = {t_ref / per_iter:.0f} iterations; every {every} iterations "
              f"(lr_refresh_steps {args.refresh_steps}) it adds {100 * t_ref / (every * per_iter):.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
