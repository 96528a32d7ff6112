"""Each section's rows in run order, run within the budgets; the ours / peer comparison."""
from __future__ import annotations

import dataclasses
import functools
import gc
import time
from typing import Any, Callable, Dict, List, Sequence, Tuple

from experiments.bench.e2e import bench_e2e, e2e_name, e2e_plan
from experiments.bench.groups import COMPARISON, bench_groups, groups_name
from experiments.bench.learner import SEED_VARIANTS, bench_learner, learner_name
from experiments.bench.peer import bench_peer
from experiments.bench.report import Budget, Report
from experiments.bench.sim import SIM_VARIANTS, SpecCache, bench_host, bench_sim, sim_name
from experiments.bench.sizes import Sizes, dims


@dataclasses.dataclass
class Ctx:
    """What every section needs: sizes, options, budget, report, env specs."""

    sz: Sizes
    repeats: int
    quick: bool
    methods: Tuple[str, ...]
    e2e_method: str
    budget: Budget
    report: Report
    specs: SpecCache
    e2e_variant: str = ""
    seed_variants: Tuple[str, ...] = SEED_VARIANTS


def run_rows(ctx: Ctx, section: str, items: Sequence[Tuple[str, Callable[[], Dict[str, Any]]]]) -> None:
    """Run each (name, thunk) of ``section`` within its budget; errors become rows."""
    ctx.budget.start(section)
    t0 = time.perf_counter()
    for name, thunk in items:
        reason = ctx.budget.refuse(section)
        if reason is not None:
            ctx.report.add(dict(section=section, name=name, status=reason))
            continue
        t, cpu = time.perf_counter(), time.process_time()
        try:
            row = thunk()
        except Exception as e:  # one failing row must not lose the others
            row = dict(section=section, name=name, status=f"error: {type(e).__name__}: {str(e)[:300]}")
        row["row_wall_s"] = time.perf_counter() - t
        row["row_cpu_s"] = time.process_time() - cpu  # host CPU (compiles), for budgeting
        ctx.budget.done(section, row["row_wall_s"])
        ctx.report.add(row)
        gc.collect()
    ctx.report.sections[section] = dict(budget_s=ctx.budget.budgets[section],
                                        elapsed_s=time.perf_counter() - t0)


def learner_items(ctx: Ctx, section: str) -> List[Tuple[str, Callable[[], Dict[str, Any]]]]:
    """The rows of ``updates`` or ``seeds`` in run order, variants next to their plain row.

    updates: per width, each method, then FoDA's (or the last method's)
    variants: flat-adam at the first width, bf16 at every width. seeds:
    each seed method x seed count, then the first method's ``ctx.seed_variants``
    rows (default bf16 and bf16 flat-adam) at the largest count.
    """
    sz, rep = ctx.sz, ctx.repeats

    def item(m, h, seeds=None, variant=""):
        return learner_name(m, h, seeds, variant), functools.partial(bench_learner, section, m, h, sz, rep, seeds, variant)

    if section == "seeds":
        h, top = sz.hiddens[0], max(sz.seed_counts)
        return [item(m, h, n) for m in sz.seed_methods for n in sz.seed_counts] + [
            item(sz.seed_methods[0], h, top, v) for v in ctx.seed_variants]
    m = ctx.methods[-1] if "foda" not in ctx.methods else "foda"
    rows = []
    for i, h in enumerate(sz.hiddens):
        rows += [item(x, h) for x in ctx.methods]
        rows += [item(m, h, None, v) for v in (("flat-adam", "bf16") if i == 0 else ("bf16",))]
    return rows


def section_items(ctx: Ctx, section: str) -> List[Tuple[str, Callable[[], Dict[str, Any]]]]:
    """The (row name, thunk) list of ``section`` in run order."""
    sz, rep = ctx.sz, ctx.repeats
    if section in ("updates", "seeds"):
        return learner_items(ctx, section)
    if section == "groups":
        per = max(1, max(sz.seed_counts) // len(COMPARISON))
        return [(groups_name(per, g), functools.partial(bench_groups, sz, rep, per, g)) for g in (False, True)]
    if section == "sim":
        top = max(sz.env_counts)  # at the most envs also random actions and the adapter alone
        return [(sim_name(e, n, v), functools.partial(bench_sim, e, n, sz, rep, ctx.specs, v))
                for n in sorted(sz.env_counts, reverse=True) for e in sz.envs
                for v in (SIM_VARIANTS if n == top else ("plain",))]
    if section == "e2e":
        return [(e2e_name(p), functools.partial(bench_e2e, p, sz, rep, ctx.specs))
                for p in e2e_plan(sz, ctx.e2e_method, ctx.e2e_variant)]
    if section == "peer":
        name = f"brax-sac {sz.peer_env} n={sz.peer_envs} ups=1"
        if ctx.quick:
            return [(name, lambda: dict(section="peer", name=name, status=(
                "skipped: quick mode (Brax SAC on an MJX humanoid is not cheap on a CPU)")))]
        return [(name, functools.partial(bench_peer, sz, rep))]
    if section == "host":
        return [(f"{t} n={sz.host_envs}", functools.partial(bench_host, t, sz, rep)) for t in sz.host_tasks]
    raise ValueError(f"unknown section {section!r}")


def compare_peer(rows: Sequence[Dict[str, Any]], sz: Sizes, method: str) -> Dict[str, Any]:
    """ours/peer env-steps/s at the same settings (our e2e row vs the peer row), if both ran."""
    ours = [r for r in rows if r["section"] == "e2e" and r["status"].startswith("ok")
            and r["settings"]["env"] == sz.peer_env and r["settings"]["num_envs"] == sz.peer_envs
            and r["settings"]["updates_per_step"] == "1" and r["settings"]["method"] == method
            and not r["settings"].get("run_vmap", False)
            and r["settings"].get("chunk_phase", "any") == "any"
            and r["settings"].get("matmul_dtype", "float32") == "float32" and not r["settings"].get("flat_adam")]
    peer = [r for r in rows if r["section"] == "peer" and r["status"].startswith("ok")]
    if not ours or not peer:
        return {"status": "not available (needs the e2e row and the peer row)"}
    o, p = ours[0]["value"], peer[0]["value"]
    return dict(status="ok", ours=o, peer=p, ratio=o / p, ours_row=ours[0]["name"], peer_row=peer[0]["name"],
                settings=f"{sz.peer_env} mjx, {sz.peer_envs} envs, 1 update/env step, "
                         f"{dims(sz.e2e_hidden)}, batch {sz.batch}, {method}")
