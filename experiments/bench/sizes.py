"""The benchmark's sections, time budgets and sizes (``FULL`` on a GPU, ``QUICK`` and ``TINY`` on a CPU)."""
from __future__ import annotations

import dataclasses
from typing import Tuple

SECTIONS = ("updates", "seeds", "groups", "sim", "e2e", "peer", "host")
BENCH_METHODS = ("sac", "lfiw", "foda", "remert", "remern")
# Seconds per section (full mode) and the first row's expected cost, used to
# skip a row that would overrun before any row of that section has run.
BUDGETS = {"updates": 90.0, "seeds": 60.0, "groups": 60.0, "sim": 70.0, "e2e": 170.0, "peer": 120.0, "host": 40.0}
FIRST_ROW_ESTIMATE = {"updates": 5.0, "seeds": 5.0, "groups": 10.0, "sim": 10.0, "e2e": 20.0, "peer": 45.0, "host": 5.0}
QUICK_BUDGETS = {s: 600.0 for s in SECTIONS}  # quick mode: never skip a row
SYNTH_OBS, SYNTH_ACT, SYNTH_EPISODE = 17, 6, 1000  # cheetah-run's dims


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Every size the sections use; ``FULL`` on the GPU, ``QUICK`` on a CPU."""

    hiddens: Tuple[Tuple[int, ...], ...] = ((256, 256), (1024, 1024))
    batch: int = 256
    buffer: int = 1 << 20  # a multiple of every env count
    fast: int = 10_000
    updates_per_call: int = 500  # learn steps per timed call (updates section)
    seed_counts: Tuple[int, ...] = (1, 8, 32, 128)
    seed_methods: Tuple[str, ...] = ("foda", "sac")
    seed_buffer: int = 1 << 17  # per seed (128 seeds x 2^17 slots fit one GPU)
    seed_updates_per_call: int = 200
    envs: Tuple[str, ...] = ("humanoid", "cheetah-run")
    env_counts: Tuple[int, ...] = (1, 16, 1024)  # sim rows
    e2e_counts: Tuple[int, ...] = (1, 16, 1024)  # e2e rows
    sim_steps: int = 300  # scan length per timed call, <= 16 envs
    sim_steps_big: int = 100  # ... for the largest env count
    e2e_work: int = 1000  # updates + 4 per iteration, per timed chunk (sets its length)
    e2e_max_iters: int = 300
    e2e_hidden: Tuple[int, ...] = (256, 256)
    peer_env: str = "humanoid"
    peer_envs: int = 16
    peer_steps_per_epoch: int = 100  # Brax training steps (of peer_envs env steps) per epoch
    peer_epochs: int = 4  # the first compiles and is dropped
    peer_prefill: int = 4096
    jit_init: bool = True  # False: build initial states eagerly (fewer compiles on a CPU)
    host_tasks: Tuple[str, ...] = ("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep", "hammer")
    host_envs: int = 16
    host_steps: int = 50  # host steps of all host_envs per timed call


FULL = Sizes()
QUICK = Sizes(hiddens=((16, 16),), batch=16, buffer=2048, fast=256, updates_per_call=20,
              seed_counts=(1, 4), seed_methods=("sac",), seed_buffer=1024, seed_updates_per_call=20,
              envs=("pendulum",), env_counts=(1, 4), e2e_counts=(4,), sim_steps=50, sim_steps_big=50, e2e_work=40,
              e2e_max_iters=30, e2e_hidden=(16, 16), jit_init=False,  # the peer is skipped
              host_tasks=("reach",), host_envs=2, host_steps=5)
# --quick --tiny (tests/test_bench.py): quick mode's rows with one hidden layer, which compile faster
TINY = dataclasses.replace(QUICK, hiddens=((16,),), e2e_hidden=(16,))


def dims(hidden) -> str:
    """A network's hidden widths as ``256x256``."""
    return "x".join(str(h) for h in hidden)
