"""``campaign status``: each entry complete, partial (the step reached) or not started, with its cost.

The status is read from the merged per-run CSVs (:mod:`experiments.campaign.store`):
an entry is complete when every one of its variant x seed runs has an
evaluation at the horizon. Its cost is measured where it ran (each program's
``timing.csv``) and otherwise projected from a rate job of its own or of its
suite (``RESULTS/rates.json``, written by ``campaign rate``): minutes of one
program = its runs x steps / (env-steps/s summed over its runs) + its first
learning chunk (the compile) + its evaluations.
"""
from __future__ import annotations

import glob
import json
import os
from typing import Dict, List, Optional

import numpy as np

from experiments.campaign import manifest, store

RATES = "rates.json"
# A machine is held 30 minutes at most, its start and the wheels' install included (about 2):
# a program longer than this cannot finish in one hold, and its entry must be split.
HOLD_MINUTES = 28.0


def timing_rate(path: str) -> dict:
    """From a program's ``timing.csv``: the median env-steps/s (summed over its runs) of its
    learning chunks after the first (which compiles), the first learning chunk's seconds and
    the median evaluation's seconds."""
    import pandas as pd

    t = pd.read_csv(path)
    if len(t) < 3:
        raise ValueError(f"{path}: {len(t)} chunks, too few to time (the first two are warm-up and compile)")
    evals = t["eval_s"].to_numpy(float)
    evals = evals[evals > 0.1]
    return {"env_steps_per_s": float(np.median(t["env_steps_per_s"].to_numpy(float)[2:])),
            "first_chunk_s": float(t["chunk_s"].iloc[1]),
            "eval_s": float(np.median(evals)) if len(evals) else 0.0, "chunks": int(len(t))}


def reached(df, e: manifest.Entry) -> Dict[str, int]:
    """``{"<variant>_seed<s>": last env step with a finite evaluation}`` for every expected run (0: none)."""
    out = {f"{v.name}_seed{s}": 0 for v in e.variants for s in range(manifest.SEEDS)}
    if df is None:
        return out
    ok = df[np.isfinite(df[e.metric].to_numpy(float))] if e.metric in df else df.iloc[:0]
    for (stem, seed), g in ok.groupby(["stem", "seed"]):
        key = f"{stem}_seed{int(seed)}"
        if key in out:
            out[key] = int(g["env_steps"].max())
    return out


def program_minutes(runs: int, steps: int, rate: dict, eval_every: int = 100_000) -> float:
    """Projected minutes of one program of ``runs`` runs to ``steps`` at ``rate`` (:func:`timing_rate`)."""
    learn = runs * steps / rate["env_steps_per_s"]
    return (learn + rate["first_chunk_s"] + (steps // eval_every) * rate["eval_s"]) / 60.0


def load_rates(results: str) -> dict:
    """``RESULTS/rates.json``: ``{entry: {program index: rate dict + runs, device, command}}``."""
    path = os.path.join(results, RATES)
    if not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def measured_rates(results: str, e: manifest.Entry) -> Dict[str, dict]:
    """The rates of ``e``'s merged programs, from their ``timing.csv`` (``{"0": rate, ...}``),
    each with the entry's device (``device.json``) and runs (the program's per-run CSVs)."""
    out = {}
    device = _device(store.entry_dir(results, e.name))
    for path in sorted(glob.glob(os.path.join(store.entry_dir(results, e.name), "p*", e.task, "timing.csv"))):
        k = os.path.basename(os.path.dirname(os.path.dirname(path)))[1:]
        runs = len(glob.glob(os.path.join(os.path.dirname(path), "*_seed*.csv*")))
        try:
            out[k] = {**timing_rate(path), "device": device, "runs": runs}
        except ValueError:
            continue
    return out


def _device(folder: str) -> str:
    try:
        with open(os.path.join(folder, "device.json")) as f:
            return json.load(f).get("device", "unknown")
    except (OSError, ValueError):
        return "unknown"


def known_rates(results: str) -> Dict[str, Dict[str, dict]]:
    """Every timed program: ``{entry: {program: rate}}`` from rate jobs and merged entries."""
    rates = load_rates(results)
    for e in manifest.ENTRIES.values():
        measured = measured_rates(results, e)
        if measured:
            rates[e.name] = {**rates.get(e.name, {}), **measured}
    return rates


def cost(e: manifest.Entry, rates: Dict[str, Dict[str, dict]]) -> Optional[dict]:
    """``{"minutes": [per program], "basis": where the rate comes from}`` or None when nothing of
    ``e`` or its suite has been timed. A program without a rate of its own takes the slowest timed
    program of ``e``, else the slowest of its suite's with as many runs a program. Only a rate of
    as many runs as the program counts (a rate job of another split does not)."""
    sizes = [len(vs) * manifest.SEEDS for vs in e.program_variants()]
    own = {k: r for k, r in rates.get(e.name, {}).items()
           if k.isdigit() and int(k) < len(sizes) and r.get("runs") == sizes[int(k)]}
    if own:
        fallback, basis = min(own.values(), key=lambda r: r["env_steps_per_s"]), "measured"
    else:
        same = [r for name, progs in rates.items() if manifest.ENTRIES[name].suite == e.suite
                for r in progs.values() if r.get("runs") == sizes[0]]
        if not same:
            return None
        fallback, basis = min(same, key=lambda r: r["env_steps_per_s"]), "projected from its suite"
    used = [own.get(str(k), fallback) for k in range(len(sizes))]
    devices = sorted({_short(r.get("device", "unknown")) for r in used})
    return {"minutes": [program_minutes(n, e.steps, r) for n, r in zip(sizes, used)],
            "basis": f"{basis} ({', '.join(devices)})"}


def _short(device: str) -> str:
    """``NVIDIA H100 80GB HBM3`` -> ``H100``."""
    for name in ("H100", "H200"):
        if name in device:
            return name
    return device


def table(results: str = store.RESULTS) -> List[dict]:
    """One row per manifest entry: name, figure, task, runs, programs, state, step reached, cost."""
    rates = known_rates(results)
    rows = []
    for e in manifest.ENTRIES.values():
        done = reached(store.load_entry(results, e), e)
        low = min(done.values())
        state = "complete" if low >= e.steps else "partial" if max(done.values()) > 0 else "not started"
        rows.append({"entry": e.name, "figure": e.figure, "task": e.task, "runs": e.runs,
                     "programs": len(e.program_variants()), "state": state, "reached": low,
                     "cost": cost(e, rates)})
    return rows


def render(rows: List[dict]) -> str:
    """The status rows as a Markdown table."""
    lines = ["| entry | figure | runs | programs | status | minutes a program | cost basis | each program in one hold |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        state = r["state"] + (f" ({r['reached']:,} steps)" if r["state"] == "partial" else "")
        c = r["cost"]
        mins = ", ".join(f"{m:.0f}" for m in c["minutes"]) if c else "not timed"
        lines.append(f"| {r['entry']} | {r['figure']} | {r['runs']} | {r['programs']} | {state} | {mins} | "
                     f"{c['basis'] if c else '-'} | {fits_a_hold(c, r['programs'])} |")
    return "\n".join(lines)


def fits_a_hold(c: Optional[dict], programs: int = 1) -> str:
    """Whether every program of a :func:`cost` fits one machine hold (:data:`HOLD_MINUTES`):
    "yes", "no: ..." (the longest program's minutes over the hold's; "split it" for an entry of
    one program), or "-" when untimed."""
    if not c:
        return "-"
    longest = max(c["minutes"])
    if longest <= HOLD_MINUTES:
        return "yes"
    over = f"{longest:.0f} > {HOLD_MINUTES:.0f} min"
    return f"no: split it ({over})" if programs == 1 else f"no: a program needs {over}"


def record_rate(results: str, name: str, program: int, timing: str, device: str, command: str) -> dict:
    """Add a rate job's :func:`timing_rate` (with runs, device and command) to ``RESULTS/rates.json``
    and keep its ``timing.csv`` beside it (``rates/<entry>-p<k>-timing.csv``); returns the record."""
    import shutil

    e = manifest.entry(name)
    rec = {**timing_rate(timing), "runs": len(e.program_variants()[program]) * manifest.SEEDS,
           "device": device, "command": command}
    rates = load_rates(results)
    rates.setdefault(name, {})[str(program)] = rec
    os.makedirs(os.path.join(results, "rates"), exist_ok=True)
    shutil.copyfile(timing, os.path.join(results, "rates", f"{name}-p{program}-timing.csv"))
    tmp = os.path.join(results, RATES + ".tmp")
    with open(tmp, "w") as f:
        json.dump(rates, f, indent=1, sort_keys=True)
    os.replace(tmp, os.path.join(results, RATES))
    return rec
