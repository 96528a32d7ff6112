"""The ``e2e`` section: env-steps/s of the scan loop's jitted chunk (act + step + insert + learn)."""
from __future__ import annotations

import math
import time
from typing import Any, Callable, Dict, List, Tuple

import jax
import jax.numpy as jnp

from experiments.bench.learner import variant_fields, variant_layout
from experiments.bench.sim import SpecCache
from experiments.bench.sizes import Sizes, dims
from experiments.bench.timing import eager, measure, rate_row, stack_runs
from foda_jax import train
from foda_jax.agent import Agent, build
from foda_jax.config import Config, hyper_for
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers


def e2e_plan(sz: Sizes, method: str = "sac", variant: str = "") -> List[Dict[str, Any]]:
    """The e2e rows, most informative first (the peer comparison's row leads).

    ``variant``: a key of ``LEARNER_VARIANTS`` applied to every row (its
    name ends with it; not compared with the peer).

    Two update ratios per env count: ``updates_per_step = 1`` (one gradient
    update per env step) and ``1/num_envs`` (one update per iteration of all
    envs; the same as the first at one env, so not repeated). The peer's
    setting also gets a ``steady`` row (the plain chunk compiled without the
    warm-up test, ``train.make_chunk``'s "learning" phase, which the scan
    loop runs when warm-up ends at a chunk boundary) and a ``run-vmap``
    row: the same chunk compiled through the run vmap (as a program of many
    runs is; the scan loop runs one run without it), which prices the vmap
    over a run axis of size 1. Run order: the peer's setting plain, steady,
    run-vmap, then the rest.
    """
    plan = []
    for env in sz.envs:
        for n in sz.e2e_counts:
            plain = dict(env=env, num_envs=n, ratio="1", ups=1.0, method=method, variant=variant)
            plan.append(plain)
            if env == sz.peer_env and n == sz.peer_envs:
                plan.append(dict(plain, steady=True))  # no warm-up test compiled
                plan.append(dict(plain, vmapped=True))  # the same chunk through the run vmap
            if n > 1:
                plan.append(dict(env=env, num_envs=n, ratio=f"1/{n}", ups=1.0 / n, method=method, variant=variant))
    return sorted(plan, key=lambda p: (_e2e_tier(p, sz), sz.envs.index(p["env"]), p["num_envs"]))


def _e2e_tier(p: Dict[str, Any], sz: Sizes) -> int:
    """Run order of an e2e row: 0 = the peer comparison's, then its steady and run-vmap
    rows (1, 2), then many envs at the low ratio, ..."""
    n, one = p["num_envs"], p["ratio"] == "1"
    if p["env"] == sz.peer_env and n == sz.peer_envs and one:
        return 2 if p.get("vmapped") else int(bool(p.get("steady")))
    big, small = max(sz.e2e_counts), min(sz.e2e_counts)
    if n == big and not one:
        return 6
    if n == small:
        return 7
    return 8 if one and n != big else 9


def e2e_config(p: Dict[str, Any], sz: Sizes) -> Tuple[Config, int]:
    """(Config, iterations per timed chunk) of one e2e row.

    The chunk length scales inversely with the work per iteration
    (updates + ~4 for the env step); warm-up ends within the first untimed chunk
    (a ``steady`` row: with it, so that chunk is all warm-up).
    ``p["variant"]`` is a ``LEARNER_VARIANTS`` key.
    """
    n = p["num_envs"]
    probe = Config(num_envs=n, updates_per_step=p["ups"])
    iters = max(2, min(sz.e2e_max_iters, round(sz.e2e_work / (probe.updates_per_iter + 4))))
    warmup = n * (iters if p.get("steady") else max(1, min(iters // 2, math.ceil(sz.batch / n))))
    cfg = Config(env=p["env"], method=p["method"], num_envs=n, updates_per_step=p["ups"],
                 warmup_steps=warmup, batch_size=sz.batch, buffer_size=sz.buffer,
                 fast_size=min(sz.fast, sz.buffer), hidden=tuple(sz.e2e_hidden),
                 **variant_fields(p.get("variant", "")))
    return cfg, iters


def e2e_name(p: Dict[str, Any]) -> str:
    """The row name of an e2e plan entry, e.g. ``humanoid n=16 ups=1 steady``."""
    return (f"{p['env']} n={p['num_envs']} ups={p['ratio']}" + (" steady" if p.get("steady") else "")
            + (f" {p['variant']}" if p.get("variant") else "")
            + (" run-vmap" if p.get("vmapped") else ""))


def vmapped_chunk(agent: Agent, iters: int) -> Callable:
    """The scan loop's chunk for one run compiled through the run vmap (as a program of many
    runs is; ``Programs`` runs a single run without it).

    Takes and returns the scan loop's run-stacked state (leading axis of 1), so
    it times against ``Programs.chunk`` on the same state; donated.
    """
    fn = jax.vmap(train.make_chunk(agent, iters, train.RUN_AXIS), axis_name=train.RUN_AXIS)
    return jax.jit(fn, donate_argnums=0)


def bench_e2e(p: Dict[str, Any], sz: Sizes, repeats: int, specs: SpecCache) -> Dict[str, Any]:
    """One ``e2e`` row: env-steps/s of the scan loop's jitted chunk (one run, vmapped as in training).

    A ``steady`` row first runs one warm-up-only chunk (untimed, its wall in
    ``warmup_chunk_s``), then times the learning-only chunk (the scan loop's
    when warm-up ends at a chunk boundary); the other rows time the chunk
    with the warm-up test (the scan loop's when it ends inside one).
    """
    cfg, iters = e2e_config(p, sz)
    agent = build(cfg, specs.get(cfg.env), variant_layout(p.get("variant", "")))
    progs = Programs(agent, iters, eval_episodes=1)
    chunk = (vmapped_chunk(agent, iters) if p.get("vmapped") else
             progs.chunk_of(iters, "learning") if p.get("steady") else progs.chunk)
    keys = jax.random.PRNGKey(0)[None]
    hypers = stack_hypers([hyper_for(cfg.method)])
    if sz.jit_init:
        state = progs.init(keys, hypers)
    else:
        state = stack_runs(eager(lambda: train.init_state(agent, keys[0], hyper_for(cfg.method)))(), keys)
    extra = {}
    if p.get("steady"):
        t0 = time.perf_counter()
        state = jax.block_until_ready(progs.chunk_of(iters, "warmup")(state))[0]
        extra["warmup_chunk_s"] = time.perf_counter() - t0
    state, first, times = measure(chunk, state, repeats)
    timed_from = (int(jnp.ravel(state.step)[0]) - repeats * iters) * cfg.num_envs
    learning = timed_from >= cfg.warmup_steps
    del state
    steps = iters * cfg.num_envs
    settings = dict(env=cfg.env, method=cfg.method, num_envs=cfg.num_envs, updates_per_step=p["ratio"],
                    updates_per_iter=cfg.updates_per_iter, hidden=dims(cfg.hidden), batch=cfg.batch_size,
                    buffer=cfg.buffer_size, warmup_steps=cfg.warmup_steps, iters_per_chunk=iters,
                    env_steps_per_chunk=steps, runs=1, run_vmap=bool(p.get("vmapped", False)),
                    matmul_dtype=cfg.matmul_dtype, flat_adam=agent.layout.flat_adam,
                    chunk_phase="learning" if p.get("steady") else "any")
    name = e2e_name(p)
    row = rate_row("e2e", name, settings, steps, "env-steps/s", first, times, chunk,
                   learning_in_timed_window=bool(learning), timed_from_env_step=timed_from, **extra)
    row["updates_per_s"] = row["value"] * cfg.updates_per_iter / cfg.num_envs
    if not learning:
        row["status"] = "ok (WARNING: warm-up not over before timing)"
    return row
