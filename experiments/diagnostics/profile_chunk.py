"""Profile one training chunk: where the device time of an e2e row goes.

    python -m experiments.diagnostics.profile_chunk --env humanoid --num-envs 16 --out OUT
    python -m experiments.diagnostics.profile_chunk --env pendulum --num-envs 4 --quick --out OUT   # CPU check
    python -m experiments.diagnostics.profile_chunk --learner-runs 20 --method foda --variant last --out OUT
    python -m experiments.diagnostics.profile_chunk \
        --compare="--tasks=cheetah-run --method=sac,lfiw,remert,foda --num-envs=16 \
        --preset=small --buffer-size=1000000 --warmup=4000" --iters 16 --out OUT

Builds the chunk of one ``experiments.bench`` e2e row (same Config, the
scan loop's jitted, run-vmapped chunk; ``--run-vmap`` for the chunk through the
run vmap), runs it twice untimed, then traces ``--calls`` calls with
``jax.profiler`` (a Perfetto trace). It then sums the trace's complete events
by name, per device/host thread, and writes the top kernels, their counts
per chunk iteration and their share of the traced time to
``OUT/profile.md`` and ``OUT/profile.json`` (Python-frame events left
out), with the device threads' time summed by kernel kind
(:func:`kernel_kind`: matmul, reduction, elementwise fusion, ...) over
every GPU stream (concurrent command buffers spread one update over many)
and how much of it overlaps (:func:`by_kind`).

``--learner-runs N`` profiles the learner alone instead: ``experiments.bench``'s
``seeds`` row (``--updates`` learn steps per call over a pre-filled buffer,
vmapped over N runs, synthetic cheetah-run dims, 256x256, batch 256), with a
``--variant`` of ``bench.LEARNER_VARIANTS``; counts are then per update.
``--compare="FLAGS"`` profiles a many-run program as ``foda-compare FLAGS``
builds it (one task; its union of learners; ``--num-seeds`` 5 unless given):
its warm-up chunk runs once untimed, then ``--iters`` learning iterations
per traced call. On a GPU the device threads' events are the kernels (and memcpys); on
a CPU they are XLA's thunks. The raw trace stays under
``OUT/trace`` (open it in Perfetto or TensorBoard).
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shlex
import sys
import time
from typing import Any, Dict, List, Optional, Sequence

import jax

from experiments import bench
from foda_jax import train
from foda_jax.agent import build
from foda_jax.config import METHODS, ConfigError, hyper_for
from foda_jax.flags import HelpFormatter, task_name
from foda_jax.runner.programs import Programs
from foda_jax.runner.spec import stack_hypers


def parser() -> argparse.ArgumentParser:
    """The CLI flags."""
    p = argparse.ArgumentParser(prog="python -m experiments.diagnostics.profile_chunk",
                                description=__doc__.split("\n")[0],
                                formatter_class=HelpFormatter)
    p.add_argument("--env", default="humanoid", type=task_name, help="task of the e2e row (either spelling)")
    p.add_argument("--num-envs", type=int, default=16, help="parallel envs of the run")
    p.add_argument("--ratio", choices=["1", "low"], default="1",
                   help="1 update per env step, or one per iteration ('low')")
    p.add_argument("--method", choices=METHODS, default="sac", help="method of the run")
    p.add_argument("--run-vmap", action="store_true", help="the chunk through the run vmap (as many runs compile it)")
    p.add_argument("--learner-runs", type=int, default=0,
                   help="profile the learner alone, vmapped over this many runs (0: the e2e chunk)")
    p.add_argument("--variant", default="", choices=list(bench.LEARNER_VARIANTS),
                   help="learner variant of --learner-runs (e.g. 'last', 'bf16')")
    p.add_argument("--updates", type=int, default=16, help="learn steps per call of --learner-runs")
    p.add_argument("--compare", default=None, metavar="FLAGS",
                   help="profile the program `foda-compare FLAGS` builds (one task), its learning chunk")
    p.add_argument("--iters", type=int, default=16, help="learning iterations per traced call of --compare")
    p.add_argument("--calls", type=int, default=3, help="traced chunk calls")
    p.add_argument("--top", type=int, default=25, help="rows in the table")
    p.add_argument("--quick", action="store_true", help="tiny sizes (CPU check)")
    p.add_argument("--resummarise", default=None, metavar="OUT",
                   help="rewrite OUT/profile.md and profile.json from OUT/trace (a profile written earlier)")
    p.add_argument("--out", default=None, help="writes OUT/profile.md, OUT/profile.json and OUT/trace")
    return p


def build_row(args) -> Dict[str, Any]:
    """(chunk fn, state, iterations per chunk, work per iteration and its unit, Config, name) of
    the requested e2e row, the learner row (``--learner-runs``) or the program (``--compare``)."""
    sz = bench.QUICK if args.quick else bench.FULL
    if args.learner_runs:
        return build_learner(args, sz)
    if args.compare is not None:
        return build_compare(args)
    n = args.num_envs
    p = dict(env=args.env, num_envs=n, ratio="1" if args.ratio == "1" else f"1/{n}",
             ups=1.0 if args.ratio == "1" else 1.0 / n, method=args.method, vmapped=args.run_vmap)
    cfg, iters = bench.e2e_config(p, sz)
    agent = build(cfg, layout=bench.variant_layout(""))
    progs = Programs(agent, iters, eval_episodes=1)
    state = progs.init(jax.random.PRNGKey(0)[None], stack_hypers([hyper_for(cfg.method)]))
    chunk = bench.vmapped_chunk(agent, iters) if args.run_vmap else progs.chunk
    return dict(chunk=chunk, state=state, iters=iters, per_iter=n, unit="env steps", cfg=cfg,
                name=bench.e2e_name(p))


def build_learner(args, sz) -> Dict[str, Any]:
    """The ``--learner-runs`` row: ``--updates`` learn steps per call, vmapped over the runs."""
    h, runs = sz.hiddens[0], args.learner_runs
    cfg = bench.learner_config(args.method, h, sz, sz.seed_buffer, args.variant)
    agent = build(cfg, bench.synthetic_spec(), bench.variant_layout(args.variant))
    init, run = bench.learner_programs(agent, args.updates, runs, sz.jit_init)
    state = init(jax.random.split(jax.random.PRNGKey(0), runs))
    return dict(chunk=run, state=state, iters=args.updates, per_iter=runs, unit="run-updates", cfg=cfg,
                name=f"learner {bench.learner_name(args.method, h, runs, args.variant)}, "
                     f"{args.updates} updates per call")


def build_compare(args) -> Dict[str, Any]:
    """The ``--compare`` row: the program of ``foda-compare FLAGS`` (one task), its state
    past warm-up (the warm-up chunk run once), and its learning-only chunk of ``--iters`` iterations."""
    from foda_jax import compare, flags  # the comparison's CLI: only this mode needs it

    cargs = compare.parser().parse_args(shlex.split(args.compare))
    tasks, methods, sweep = compare.resolve(cargs)
    if len(tasks) != 1:
        raise ValueError(f"--compare takes one task, got {', '.join(tasks)}")
    cfg = compare.task_config(cargs, tasks[0], methods)
    rs = flags.grid(cargs, cfg, methods, variants=True, sweep_eta0=sweep)
    progs = Programs(build(cfg, layout=flags.layout_from_args(cargs)), args.iters, eval_episodes=1)
    state = progs.init(rs.keys, rs.hypers)
    warm = train.first_learning_iter(cfg)
    if warm:
        state = jax.block_until_ready(progs.chunk_of(warm, "warmup")(state)[0])
    name = f"{tasks[0]} {'/'.join(methods)} x{cargs.num_seeds} seeds ({rs.num_runs} runs), n={cfg.num_envs} per run"
    return dict(chunk=progs.chunk_of(args.iters, "learning"), state=state, iters=args.iters,
                per_iter=cfg.num_envs * rs.num_runs, unit="env steps", cfg=cfg, name=name)


def trace_calls(chunk, state, calls: int, trace_dir: str):
    """Two untimed calls, then ``calls`` traced ones; returns (state, wall seconds traced)."""
    for _ in range(2):
        state = jax.block_until_ready(chunk(state)[0])
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        for _ in range(calls):
            state = jax.block_until_ready(chunk(state)[0])
        wall = time.perf_counter() - t0
    return state, wall


def load_events(trace_dir: str) -> List[Dict[str, Any]]:
    """The complete ('X') events of the newest Perfetto trace under ``trace_dir``, with thread names."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True), key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1], "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") in ("process_name", "thread_name"):
            names[(e.get("pid"), e.get("tid") if e["name"] == "thread_name" else None)] = e["args"]["name"]
    out = []
    for e in events:
        if e.get("ph") == "X" and "dur" in e and not str(e.get("name", "")).startswith("$"):  # "$": Python frames
            where = f"{names.get((e.get('pid'), None), e.get('pid'))} / {names.get((e.get('pid'), e.get('tid')), e.get('tid'))}"
            out.append(dict(name=e.get("name", "?"), dur_us=float(e["dur"]), where=where, ts=float(e.get("ts", 0.0)),
                            launch=(e.get("args") or {}).get("kernel_details", "")))  # GPU: grid, block, occupancy
    return out


def _innermost_at(host: Sequence[Dict[str, Any]], times: Sequence[float]) -> List[Optional[str]]:
    """For ascending ``times``, the name of the innermost event of one host thread open at each
    (its events nest; sorted by start), or None."""
    out, stack, i = [], [], 0
    for t in times:
        while i < len(host) and host[i]["ts"] <= t:
            e = host[i]
            while stack and stack[-1]["ts"] + stack[-1]["dur_us"] <= e["ts"]:
                stack.pop()
            stack.append(e)
            i += 1
        while stack and stack[-1]["ts"] + stack[-1]["dur_us"] < t:
            stack.pop()
        out.append(stack[-1]["name"] if stack else None)
    return out


def device_gaps(events: Sequence[Dict[str, Any]], top: int, min_us: float = 5.0) -> Dict[str, Any]:
    """Idle time of the busiest device thread between its events (kernels, memcpys).

    A gap is the time from the end of the work so far to the next event's
    start on that thread. Gaps of at least ``min_us`` are summed by the name
    of the event that ENDS them (the work the device waited for) and by the
    innermost event of the busiest host thread open when the gap ended (what
    the host was doing as the device started again). Returns {} if the trace
    has no device thread.
    """
    busy = collections.Counter()
    for e in events:
        busy[e["where"]] += e["dur_us"]
    dev = [w for w in busy if "device" in w.lower() or "gpu" in w.lower()]
    hosts = [w for w in busy if w not in dev]
    if not dev:
        return {}
    thread = max(dev, key=busy.__getitem__)
    kern = sorted((e for e in events if e["where"] == thread), key=lambda e: e["ts"])
    gaps, end = [], kern[0]["ts"] + kern[0]["dur_us"]
    for e in kern[1:]:
        if e["ts"] - end >= min_us:
            gaps.append((e["ts"], e["ts"] - end, e["name"][:80]))
        end = max(end, e["ts"] + e["dur_us"])
    by_next, by_host = collections.Counter(), collections.Counter()
    main_host = max(hosts, key=busy.__getitem__) if hosts else None
    host = sorted((e for e in events if e["where"] == main_host), key=lambda e: e["ts"])
    for (t, gap, name), h in zip(gaps, _innermost_at(host, [g[0] for g in gaps])):
        by_next[name] += gap
        by_host[(h or "(none)")[:80]] += gap
    return dict(thread=thread, span_ms=(end - kern[0]["ts"]) / 1e3, idle_ms=sum(g[1] for g in gaps) / 1e3,
                gaps=len(gaps), min_gap_us=min_us,
                by_next=[dict(name=n, idle_ms=v / 1e3) for n, v in by_next.most_common(top)],
                by_host=[dict(name=n, idle_ms=v / 1e3) for n, v in by_host.most_common(top)])


KINDS = (  # (kind, substrings of a kernel's name), first match wins
    # (XLA's CPU backend hands its dots to YNNPACK / XNNPACK as "ynn_fusion" / "xnn_fusion" thunks)
    ("matmul", ("gemm", "xmma", "cutlass", "cublas", "dot", "ynn_fusion", "xnn_fusion")),
    ("memcpy/memset", ("memcpy", "memset")),
    ("reduction", ("reduce", "reduction")),
    ("gather/scatter/slice", ("gather", "scatter", "dynamic", "slice")),
    ("copy/transpose", ("copy", "transpose", "concatenate")),
    ("rng", ("threefry", "rng", "random")),
    ("elementwise fusion", ("fusion", "loop_", "multiply", "add", "select")),
)


def kernel_kind(name: str) -> str:
    """The kind of a device event from its name (XLA's fusion names say what they end in;
    cuBLAS and Triton matmuls carry gemm/xmma/cutlass/dot, the CPU's library dots ynn_/xnn_fusion),
    or "other"."""
    low = name.lower()
    return next((k for k, subs in KINDS if any(x in low for x in subs)), "other")


def _active_us(events: Sequence[Dict[str, Any]]) -> float:
    """Microseconds during which at least one of ``events`` (with ``ts`` and ``dur_us``) runs."""
    total, end = 0.0, float("-inf")
    for e in sorted(events, key=lambda e: e["ts"]):
        lo, hi = max(e["ts"], end), e["ts"] + e["dur_us"]
        if hi > lo:
            total += hi - lo
        end = max(end, hi)
    return total


def by_kind(events: Sequence[Dict[str, Any]], calls: int, iters: int, top: int = 25) -> Dict[str, Any]:
    """The device threads' events (on a GPU every stream, since concurrent command buffers spread
    one update over many; with no device thread the busiest thread's) summed by
    :func:`kernel_kind`: per kind its count and time per iteration (us) and share of the summed
    time; the ``top`` kernels by time (per kernel also its kind and mean duration); and
    ``active_us_per_iter``, the time per iteration during which at least one of them runs, with
    ``overlap`` = summed / active (1: one after another; both None on a host thread, whose
    events nest)."""
    busy = collections.Counter()
    for e in events:
        busy[e["where"]] += e["dur_us"]
    if not busy:
        return {}
    dev = [w for w in busy if "device" in w.lower() or "gpu" in w.lower()]
    on_device = bool(dev)  # else a host thread, whose events nest: no overlap to measure
    dev = dev or [max(busy, key=busy.__getitem__)]
    mine = [e for e in events if e["where"] in set(dev)]
    total = sum(busy[w] for w in dev)
    kinds, kernels = collections.defaultdict(lambda: [0, 0.0]), collections.defaultdict(lambda: [0, 0.0])
    launch: Dict[str, str] = {}
    for e in mine:
        for acc in (kinds[kernel_kind(e["name"])], kernels[e["name"]]):
            acc[0] += 1
            acc[1] += e["dur_us"]
        launch.setdefault(e["name"], e.get("launch", ""))
    n = calls * iters
    rows = [dict(kind=k, per_iter=c / n, us_per_iter=d / n, share=d / total) for k, (c, d) in kinds.items()]
    rows.sort(key=lambda r: -r["us_per_iter"])
    kern = [dict(name=k, kind=kernel_kind(k), per_iter=c / n, us_per_iter=d / n, us_each=d / c, launch=launch[k])
            for k, (c, d) in kernels.items()]
    kern.sort(key=lambda r: -r["us_per_iter"])
    active = _active_us(mine) if on_device else None
    return dict(thread=dev[0] if len(dev) == 1 else f"{len(dev)} device threads", threads=len(dev),
                us_per_iter=total / n, active_us_per_iter=None if active is None else active / n,
                overlap=total / active if active else None,
                kernels_per_iter=sum(r["per_iter"] for r in rows), rows=rows, kernels=kern[:top])


def summarise(events: Sequence[Dict[str, Any]], calls: int, iters: int, top: int) -> Dict[str, Any]:
    """Per (thread, name): count, total ms, per-iteration count, share of its thread's busy time."""
    per = collections.defaultdict(lambda: [0, 0.0])
    busy = collections.Counter()
    for e in events:
        k = (e["where"], e["name"])
        per[k][0] += 1
        per[k][1] += e["dur_us"]
        busy[e["where"]] += e["dur_us"]
    rows = [dict(where=w, name=n, count=c, total_ms=d / 1e3, per_iter=c / (calls * iters),
                 share=d / busy[w] if busy[w] else 0.0) for (w, n), (c, d) in per.items()]
    rows.sort(key=lambda r: -r["total_ms"])
    threads = [dict(where=w, busy_ms=b / 1e3, events=sum(r["count"] for r in rows if r["where"] == w))
               for w, b in busy.most_common()]
    return dict(threads=threads, top=rows[:top])


def _launch(details: str) -> str:
    """'regs:222 ... grid:640,1,1 block:64,1,1 occ_pct:6.25' -> 'grid 640, block 64, occupancy 6.25%'."""
    f = dict(x.split(":", 1) for x in details.split() if ":" in x)
    if not {"grid", "block"} <= set(f):
        return ""
    occ = f", occupancy {f['occ_pct']}%" if "occ_pct" in f else ""
    return f"grid {f['grid'].split(',')[0]}, block {f['block'].split(',')[0]}{occ}"


def write_report(out: str, meta: Dict[str, Any], summary: Dict[str, Any]) -> str:
    """OUT/profile.json and OUT/profile.md; returns the Markdown text."""
    with open(os.path.join(out, "profile.json"), "w") as f:
        json.dump(dict(meta, **summary), f, indent=1)
    lines = [f"# Profile: {meta['row']}", "", f"{meta['device']}, jax {meta['jax']}; {meta['calls']} traced calls x "
             f"{meta['iters']} iterations ({meta['work_per_call']} {meta['unit']} per call), "
             f"{meta['wall_s']:.3f} s wall traced ({meta['work_per_s']:,.0f} {meta['unit']}/s).", "",
             "| thread | busy ms | events |", "|---|---|---|"]
    lines += [f"| {t['where']} | {t['busy_ms']:.1f} | {t['events']} |" for t in summary["threads"]]
    lines += ["", "| thread | event | count | per iteration | total ms | share of thread |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['where']} | `{r['name'][:80]}` | {r['count']} | {r['per_iter']:.2f} | {r['total_ms']:.2f} | "
              f"{100 * r['share']:.1f}% |" for r in summary["top"]]
    k = summary.get("kinds") or {}
    if k:
        overlap = "" if k.get("overlap") is None else (
            f"; at least one running {k['active_us_per_iter']:,.1f} us per iteration, {k['overlap']:.2f}x overlap")
        lines += ["", f"By kind, on `{k['thread']}` ({k['us_per_iter']:,.1f} us of events and {k['kernels_per_iter']:,.1f} "
                  f"events per iteration{overlap}):", "", "| kind | kernels per iteration | us per iteration | share |",
                  "|---|---|---|---|"]
        lines += [f"| {r['kind']} | {r['per_iter']:.1f} | {r['us_per_iter']:.1f} | {100 * r['share']:.1f}% |"
                  for r in k["rows"]]
        lines += ["", "| kernel | kind | per iteration | us per iteration | us each | launch (GPU) |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| `{r['name'][:80]}` | {r['kind']} | {r['per_iter']:.2f} | {r['us_per_iter']:.1f} | "
                  f"{r['us_each']:.1f} | {_launch(r.get('launch', ''))} |" for r in k["kernels"]]
    g = summary.get("gaps") or {}
    if g:
        lines += ["", f"Device idle on `{g['thread']}`: {g['idle_ms']:.1f} ms of a {g['span_ms']:.1f} ms span in "
                  f"{g['gaps']} gaps of at least {g['min_gap_us']:g} us.", "",
                  "| the gap ended with (device event) | idle ms |", "|---|---|"]
        lines += [f"| `{r['name']}` | {r['idle_ms']:.2f} |" for r in g["by_next"]]
        lines += ["", "| host event open as the gap ended | idle ms |", "|---|---|"]
        lines += [f"| `{r['name']}` | {r['idle_ms']:.2f} |" for r in g["by_host"]]
    text = "\n".join(lines) + "\n"
    with open(os.path.join(out, "profile.md"), "w") as f:
        f.write(text)
    return text


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point: build, trace, summarise; exit 2 on a bad flag or unknown env."""
    args = parser().parse_args(argv)
    if args.resummarise:
        return resummarise(args.resummarise, args.top)
    if args.num_envs < 1 or args.calls < 1 or args.learner_runs < 0 or args.updates < 2:
        print("error: --num-envs and --calls must be positive, --learner-runs not negative, --updates >= 2",
              file=sys.stderr)
        return 2
    if not args.out:
        print("error: --out is required (or --resummarise OUT)", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    try:
        row = build_row(args)
    except (ValueError, ConfigError) as e:  # unknown env, bad sizes
        print(f"error: {e}", file=sys.stderr)
        return 2
    trace_dir = os.path.join(args.out, "trace")
    _, wall = trace_calls(row["chunk"], row["state"], args.calls, trace_dir)
    work = row["iters"] * row["per_iter"]
    meta = dict(row=row["name"], device=jax.devices()[0].device_kind, jax=jax.__version__, calls=args.calls,
                iters=row["iters"], unit=row["unit"], work_per_call=work, wall_s=wall,
                work_per_s=args.calls * work / wall)
    print(report(args.out, meta, args.top))
    return 0


META_KEYS = ("row", "device", "jax", "calls", "iters", "unit", "work_per_call", "wall_s", "work_per_s")


def report(out: str, meta: Dict[str, Any], top: int) -> str:
    """Summarise the trace under ``out/trace`` into ``out/profile.md`` and ``profile.json``."""
    events = load_events(os.path.join(out, "trace"))
    calls, iters = meta["calls"], meta["iters"]
    summary = dict(summarise(events, calls, iters, top), kinds=by_kind(events, calls, iters, top),
                   gaps=device_gaps(events, top))
    return write_report(out, meta, summary)


def resummarise(out: str, top: int) -> int:
    """``--resummarise OUT``: the report of a profile written earlier (its trace and
    profile.json's header), rewritten by this version of the summary."""
    try:
        with open(os.path.join(out, "profile.json")) as f:
            meta = {k: v for k, v in json.load(f).items() if k in META_KEYS}
        print(report(out, meta, top))
    except (OSError, KeyError, ValueError) as e:
        print(f"error: cannot re-read the profile in {out}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
