"""The paper's experiment as a list of entries (Figures 5, 6, 7 and A1).

An entry is one task, its variants (methods, or FoDA at another eta0, or an
ablation of its Delta) x 5 seeds, to the paper's horizon, with one set of
settings for every entry (:data:`SETTINGS`). It runs as one program of all
its runs, or as several independent programs (:attr:`Entry.programs`) where
one does not fit a card. Its results live in ``docs/results/campaign/<name>/``;
its status is read from there (:mod:`experiments.campaign.status`), never
from a hand-kept list.
"""
from __future__ import annotations

import dataclasses
from typing import Dict, List, Tuple

SEEDS = 5
SCRIPTS = {"foda_jax.compare": "foda-compare"}  # a program's module -> its console script (pyproject)
# The settings of every entry, as compare flags (one update per env step).
# How they differ from the paper is stated once on docs/results.md.
SETTINGS = ("--num-envs=80", "--preset=small", "--warmup=10000", "--chunk-steps=10000",
            "--eval-every=100000", "--eval-episodes=10", "--checkpoint-every=100000000",
            "--train-metrics=last", "--precompile", "--no-progress", "--no-plots")


@dataclasses.dataclass(frozen=True)
class Variant:
    """One curve of an entry: a method with its flags (``--eta0`` for FoDA's sweep)."""

    name: str  # the per-run CSV stem before ``_seed<k>``, e.g. "foda" or "foda_eta0-5"
    method: str
    eta0: float | None = None


@dataclasses.dataclass(frozen=True)
class Entry:
    """One task of one figure: its variants x :data:`SEEDS` seeds to ``steps`` env steps.

    ``programs`` splits the variants into independent programs (indices into
    ``variants``); one program of all of them when None.
    """

    name: str
    figure: str
    suite: str
    task: str
    variants: Tuple[Variant, ...]
    steps: int
    metric: str = "eval_return"
    programs: Tuple[Tuple[int, ...], ...] | None = None
    split_why: str = ""  # why ``programs`` splits the entry, as the results page says it

    @property
    def runs(self) -> int:
        """Runs of the entry: variants x seeds."""
        return len(self.variants) * SEEDS

    def program_variants(self) -> List[Tuple[Variant, ...]]:
        """The variants of each program, in order."""
        if self.programs is None:
            return [self.variants]
        return [tuple(self.variants[i] for i in p) for p in self.programs]


def _methods(*names: str) -> Tuple[Variant, ...]:
    return tuple(Variant(n, n) for n in names)


COMPARISON = _methods("sac", "lfiw", "remert", "foda")
METAWORLD = _methods("sac", "lfiw", "remern", "foda")
# Figure 7: FoDA's eta0 (10 is Figure 5's foda) and which part of Delta carries its effect
ETA0_AND_ABLATIONS = (Variant("foda_eta0-5", "foda", 5.0), Variant("foda_eta0-15", "foda", 15.0),
                      Variant("foda-c", "foda-c"), Variant("foda-v", "foda-v"))

DMC = ("walker-run", "fish-swim", "hopper-hop", "hopper-stand", "cheetah-run", "humanoid-stand")
MUJOCO = ("humanoid", "ant", "halfcheetah", "hopper", "walker2d")
METAWORLD_TASKS = ("stick-push", "pick-place", "basketball", "peg-insert-side", "sweep", "hammer")
# Two programs of two variants each, where one of four does not fit: 20 Brax humanoid replay
# buffers of 1M slots do not fit one card beside the rest.
HALVES = ((0, 1), (2, 3))
HUMANOID_SPLIT = "20 Brax humanoid replay buffers of 1M slots do not fit one card beside the rest"
# One program a method for MetaWorld, which steps on the host's 16 CPUs: a 10-run program of
# sac + lfiw needs about 41 minutes (about 33 with the host loop's halves, docs/performance.md).
ONE_EACH = ((0,), (1,), (2,), (3,))
METAWORLD_SPLIT = ("MetaWorld steps on the host's 16 CPUs: a 10-run program needs about 33 minutes "
                   "even with its runs in two halves, over a machine hold")

def _entries() -> List[Entry]:
    out = [Entry(f"fig5-{t}", "5", "dmc", t, COMPARISON, 2_000_000) for t in DMC]
    out += [Entry(f"fig6-{t}", "6", "mujoco", t, COMPARISON, 2_000_000, programs=HALVES if t == "humanoid" else None,
                  split_why=HUMANOID_SPLIT if t == "humanoid" else "") for t in MUJOCO]
    out += [Entry(f"fig7-{t}", "7", "dmc", t, ETA0_AND_ABLATIONS, 2_000_000) for t in ("cheetah-run", "walker-run")]
    out += [Entry(f"figA1-{t}", "A1", "metaworld", t, METAWORLD, 1_500_000, metric="eval_success",
                  programs=ONE_EACH, split_why=METAWORLD_SPLIT) for t in METAWORLD_TASKS]
    return out


ENTRIES: Dict[str, Entry] = {e.name: e for e in _entries()}
FIGURES = ("5", "6", "7", "A1")


def split_entries() -> List[str]:
    """One line per reason an entry is split: its entries and their programs' variants."""
    by_reason: Dict[str, List[Entry]] = {}
    for e in ENTRIES.values():
        if e.programs is not None:
            by_reason.setdefault(e.split_why or "(no reason recorded)", []).append(e)
    lines = []
    for why, es in by_reason.items():
        progs = " | ".join("+".join(v.name for v in vs) for vs in es[0].program_variants())
        lines.append(f"{', '.join(e.name for e in es)}: {len(es[0].programs)} programs ({progs}), as {why}.")
    return lines


def entry(name: str) -> Entry:
    """The entry called ``name``; ValueError naming the known ones otherwise."""
    if name not in ENTRIES:
        raise ValueError(f"unknown entry {name!r}; known: {', '.join(ENTRIES)}")
    return ENTRIES[name]


def program_argv(e: Entry, variants: Tuple[Variant, ...], run_dir: str, max_minutes: float | None) -> List[str]:
    """The ``foda-compare`` arguments of one program of ``e``."""
    methods = list(dict.fromkeys(v.method for v in variants))
    eta0s = [v.eta0 for v in variants if v.eta0 is not None]
    argv = [f"--suite={e.suite}", f"--tasks={e.task}", f"--method={','.join(methods)}",
            f"--num-seeds={SEEDS}", f"--steps={e.steps}", *SETTINGS]
    if eta0s:
        argv.append("--eta0=" + ",".join(f"{x:g}" for x in eta0s))
    if max_minutes is not None:
        argv.append(f"--max-minutes={max_minutes:g}")
    return argv + [f"--run-dir={run_dir}"]


def program_module(variants: Tuple[Variant, ...]) -> str:
    """The module a program runs, ``foda_jax.compare`` (several ``--eta0`` values sweep FoDA's):
    ``campaign run`` starts it as ``python -m`` with its own interpreter."""
    return "foda_jax.compare"


def program_command(variants: Tuple[Variant, ...], argv: List[str]) -> str:
    """One program as a shell command, spelled as its console script: ``foda-compare ARGS``."""
    return " ".join([SCRIPTS[program_module(variants)], *argv])
