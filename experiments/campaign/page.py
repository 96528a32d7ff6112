"""``campaign page``: the campaign's tables, verdicts, ablation rows and figures, drawn from
the merged per-run CSVs, written into docs/results.md between two marker lines.

Per task (one entry): the final evaluation (mean ± std over seeds and IQM) of
every variant at the last step all its runs reached, FoDA's probability of
improvement over each baseline with a 95% stratified-bootstrap interval, the
runs that collapse, the paper's claim and our verdict:

* **agrees**: every baseline's interval lies above 0.5 (FoDA better than each);
* **disagrees**: some baseline's interval lies below 0.5 (that baseline better);
* **within seed noise**: otherwise.

A run collapses when, after the first half of its horizon, an evaluation
falls below 10% of the best evaluation of its variant on the task, on
reference-normalised scores (``foda_jax.analysis.references``; raw scores
where the task has no reference, said so in the table). A run that diverged
(its learners frozen at their last finite values, docs/runs.md) is counted
in that column too and keeps its frozen policy's evaluations.
"""
from __future__ import annotations

import os
from typing import Dict, List, Optional

import numpy as np

from experiments.campaign import manifest, status, store
from foda_jax.analysis import stats
from foda_jax.analysis.references import normaliser

BEGIN, END = "<!-- campaign:begin -->", "<!-- campaign:end -->"
CLAIMS = {"5": "FoDA above SAC, LFIW and ReMERT", "6": "FoDA at least as good; better on some tasks",
          "A1": "FoDA completes the task, more efficiently", "7": "eta0 from 5 to 15 only slightly hurts"}
COLLAPSE_FRAC = 0.1
SUITE_TITLES = {"dmc": "DM Control (Figure 5)", "mujoco": "Brax MuJoCo (Figure 6)",
                "metaworld": "MetaWorld (Figure A1)"}


def scores_at(df, e: manifest.Entry, step: int) -> Dict[str, np.ndarray]:
    """``{variant name: evaluation of each seed at env step ``step``}`` (seeds in order)."""
    d = df[(df["env_steps"] == step) & np.isfinite(df[e.metric].to_numpy(float))]
    return {v.name: d[d["stem"] == v.name].sort_values("seed")[e.metric].to_numpy(float)
            for v in e.variants if (d["stem"] == v.name).any()}


def collapses(df, e: manifest.Entry, horizon: int) -> Dict[str, int]:
    """``{variant: runs whose evaluation after horizon/2 falls below 10% of the variant's best}``."""
    norm, _ = normaliser(e.task, e.metric)
    out = {}
    d = df[np.isfinite(df[e.metric].to_numpy(float))]
    for v in e.variants:
        g = d[d["stem"] == v.name]
        if not len(g):
            continue
        x = norm(g[e.metric].to_numpy(float))
        best = np.max(x)
        late = g["env_steps"].to_numpy() > horizon / 2
        out[v.name] = int(sum(np.any((x < COLLAPSE_FRAC * best) & late & (g["seed"].to_numpy() == s))
                              for s in np.unique(g["seed"])))
    return out


def diverged(df, e: manifest.Entry) -> Dict[str, int]:
    """``{variant: runs recorded as diverged (frozen) in their per-run CSV}`` (``diverged_at``)."""
    if "diverged_at" not in df:
        return {}
    d = df[np.isfinite(df["diverged_at"].to_numpy(float))]
    return {v: int(g["seed"].nunique()) for v, g in d.groupby("stem")}


def verdict(intervals: List[tuple]) -> str:
    """agrees / disagrees / within seed noise from (point, low, high) probabilities of improvement."""
    if not intervals:
        return "-"
    if all(lo > 0.5 for _, lo, _ in intervals):
        return "agrees"
    if any(hi < 0.5 for _, _, hi in intervals):
        return "disagrees"
    return "within seed noise"


def poi(x: np.ndarray, y: np.ndarray, reps: int) -> tuple:
    """P(X > Y) on one task with its 95% interval (runs resampled within each variant)."""
    return stats.poi_ci([x], [y], reps=reps)


def _fmt_poi(p) -> str:
    return f"{p[0]:.2f} [{p[1]:.2f}, {p[2]:.2f}]"


def entry_summary(results: str, e: manifest.Entry, reps: int = 2000) -> Optional[dict]:
    """The numbers of one entry's row, or None when nothing of it is merged."""
    df = store.load_entry(results, e)
    if df is None:
        return None
    done = status.reached(df, e)
    step = min(done.values())
    if step == 0:
        return None
    final = scores_at(df, e, step)
    fodas = [v.name for v in e.variants if v.method == "foda"]
    ours = fodas[0] if fodas else None
    pois = {b: poi(final[ours], final[b], reps) for b in final if ours and b != ours and b in
            {v.name for v in e.variants if not v.method.startswith("foda")}}
    return {"entry": e, "step": step, "final": final, "pois": pois,
            "collapses": collapses(df, e, e.steps), "diverged": diverged(df, e),
            "normalised": normaliser(e.task, e.metric)[1]}


def suite_table(rows: List[dict]) -> str:
    """One suite's Markdown table: a row per task (entry summaries of one figure)."""
    variants = [v.name for v in rows[0]["entry"].variants]
    head = ["task", "steps", "seeds"] + [f"{v}: mean ± std (IQM)" for v in variants]
    head += [f"P(foda > {b})" for b in variants if b != "foda"] + ["collapsed runs", "paper", "verdict"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        e, f = r["entry"], r["final"]
        seeds = min(len(s) for s in f.values())
        cells = [e.task, f"{r['step']:,}" + ("" if r["step"] >= e.steps else f" of {e.steps:,}"), str(seeds)]
        cells += [f"{np.mean(f[v]):.1f} ± {np.std(f[v]):.1f} ({stats.iqm(f[v]):.1f})" if v in f else "-"
                  for v in variants]
        cells += [_fmt_poi(r["pois"][b]) if b in r["pois"] else "-" for b in variants if b != "foda"]
        collapsed = ", ".join(f"{v} {n}" for v, n in r["collapses"].items() if n) or "none"
        frozen = ", ".join(f"{v} {n}" for v, n in r.get("diverged", {}).items() if n)
        cells.append(collapsed + ("" if r["normalised"] else " (raw scores)") + (f"; diverged: {frozen}" if frozen else ""))
        v = verdict(list(r["pois"].values()))
        cells += [CLAIMS[e.figure], v if r["step"] >= e.steps else f"provisional: {v}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def ablation_table(results: str, reps: int = 2000) -> Optional[str]:
    """Figure 7's rows: each eta0 and ablation variant against Figure 5's foda (eta0 = 10) and
    sac of the same task at the step both entries reached, with the share of FoDA's effect
    (foda - sac, in final mean) that the variant keeps."""
    lines = ["| task | steps | variant | mean ± std | P(variant > foda eta0=10) | share of foda's effect over sac kept | paper | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for e in (x for x in manifest.ENTRIES.values() if x.figure == "7"):
        base_e = manifest.ENTRIES[f"fig5-{e.task}"]
        df, base = store.load_entry(results, e), store.load_entry(results, base_e)
        if df is None or base is None:
            continue
        step = min(min(status.reached(df, e).values()), min(status.reached(base, base_e).values()))
        if step == 0:
            continue
        final, ref = scores_at(df, e, step), scores_at(base, base_e, step)
        effect = np.mean(ref["foda"]) - np.mean(ref["sac"])
        for v in e.variants:
            if v.name not in final:
                continue
            x = final[v.name]
            p = poi(x, ref["foda"], reps)
            kept = (np.mean(x) - np.mean(ref["sac"])) / effect if abs(effect) > 1e-9 else float("nan")
            claim = CLAIMS["7"] if v.eta0 is not None else "(not in the paper)"
            verdict_ = ("disagrees" if p[2] < 0.5 else "agrees") if v.eta0 is not None else "-"
            lines.append(f"| {e.task} | {step:,} | {v.name} | {np.mean(x):.1f} ± {np.std(x):.1f} | {_fmt_poi(p)} | "
                         f"{kept:.2f} (effect {effect:+.1f}) | {claim} | {verdict_} |")
    return "\n".join(lines) if len(lines) > 2 else None


def aggregates(summaries: List[dict], reps: int = 2000) -> Optional[str]:
    """Reference-normalised IQM per variant and P(foda > baseline) over a suite's complete
    tasks, once at least 3 are complete; None before."""
    from foda_jax.analysis import aggregate

    done = [s for s in summaries if s["step"] >= s["entry"].steps and s["normalised"]]
    if len(done) < 3:
        return None
    normed = {s["entry"].task: {v: normaliser(s["entry"].task, s["entry"].metric)[0](x)
                                for v, x in s["final"].items()} for s in done}
    variants = [v.name for v in done[0]["entry"].variants]
    agg = aggregate.aggregate(normed, variants, reps)
    lines = [f"Over {len(done)} complete tasks, reference-normalised:", "",
             "| variant | IQM [95% CI] | mean [95% CI] | runs |", "|---|---|---|---|"]
    lines += [f"| {v} | {a['iqm']:.3f} [{a['ci_low']:.3f}, {a['ci_high']:.3f}] | {a['mean']:.3f} "
              f"[{a['mean_ci_low']:.3f}, {a['mean_ci_high']:.3f}] | {a['runs']} |" for v, a in agg.items()]
    pairs = [p for p in aggregate.improvement_pairs(normed, variants, reps) if p["x"] == "foda"]
    lines += ["", "| P(foda > ...) | value [95% CI] | tasks |", "|---|---|---|"]
    lines += [f"| {p['y']} | {p['poi']:.2f} [{p['ci_low']:.2f}, {p['ci_high']:.2f}] | {p['tasks']} |" for p in pairs]
    return "\n".join(lines)


def draw(results: str, figure: str, path: str) -> Optional[str]:
    """The analogue of the paper's figure: one panel a task, mean ± 1 std over seeds."""
    import pandas as pd

    from foda_jax.analysis import figures, plot

    frames, variants, metric = [], [], "eval_return"
    for e in (x for x in manifest.ENTRIES.values() if x.figure == figure):
        entries = [e] + ([manifest.ENTRIES[f"fig5-{e.task}"]] if figure == "7" else [])
        for x in entries:
            df = store.load_entry(results, x)
            if df is None:
                continue
            keep = [v.name for v in x.variants if figure != "7" or x is e or v.name in ("foda", "sac")]
            df = df[df["stem"].isin(keep)].assign(variant=lambda d: d["stem"], task=x.task)
            frames.append(df)
            variants += [v for v in keep if v not in variants]
            metric = x.metric
    if not frames:
        return None
    df = pd.concat(frames, ignore_index=True)
    tasks = list(dict.fromkeys(df["task"]))
    return figures.plot_curves(plot.curves(df, metric, "std"), tasks, variants, metric,
                               plot.BANDS["std"], path)


SETTINGS_TEXT = """Every entry runs with one set of settings: the `small` preset (256x256
networks, batch 256, critic lr 1e-4, actor and temperature lr 3e-4, replay
buffer 1,000,000, LFIW fast buffer 10,000, 10,000 random warm-up steps), 80
envs per run with 80 gradient updates per iteration (one update per env
step), 10 mean-action evaluation episodes every 100,000 steps, 5 seeds
(0-4) per variant, float32 matmuls. Where it differs from the paper: the
paper's networks are 1024x1024, and it steps one env per run with one
update per step; here 80 envs feed one run's buffer, so a run's data is
collected by 80 copies of its policy between updates. A task's runs share
one program (all 20 vmapped) unless an entry says it is split; runs are
independent either way. The full flags: `python -m experiments.campaign
command ENTRY`."""


def render(results: str = store.RESULTS, reps: int = 2000, figures_dir: Optional[str] = None) -> str:
    """The campaign's Markdown block: settings, status, a table and a figure per suite,
    Figure 7's rows, aggregates, and how to reproduce an entry. Figures are written to
    ``figures_dir`` (default ``results``) and linked relative to docs/."""
    figures_dir = figures_dir or results
    out = ["## The paper's experiment", "", SETTINGS_TEXT, "",
           "Status (`python -m experiments.campaign status`; minutes a program: measured where it ran, "
           "else projected from a rate job):", "", status.render(status.table(results)), "",
           "Split entries (the comparison holds: runs are independent):", "",
           *[f"* {line}" for line in manifest.split_entries()], ""]
    for suite, fig in (("dmc", "5"), ("mujoco", "6"), ("metaworld", "A1")):
        entries = [e for e in manifest.ENTRIES.values() if e.figure == fig]
        rows = [s for s in (entry_summary(results, e, reps) for e in entries) if s]
        out += [f"### {SUITE_TITLES[suite]}", ""]
        if not rows:
            out += ["No entry has run yet.", ""]
            continue
        out += ["Final evaluation at the last step every run reached (a partial entry's verdict is "
                "provisional); P(foda > b) with its 95% stratified-bootstrap interval.", "",
                suite_table(rows), ""]
        agg = aggregates(rows, reps)
        out += [agg, ""] if agg else ["Suite aggregates follow once 3 of its tasks are complete.", ""]
        out += _figure(results, fig, figures_dir)
    out += ["### eta0 and the parts of Delta (Figure 7)", ""]
    abl = ablation_table(results, reps)
    out += ([abl, "", "`foda-c` keeps only C_t in Delta and `foda-v` only V(s') - V(s0) "
             "(docs/methods.md); the share kept is (mean(variant) - mean(sac)) / (mean(foda) - "
             "mean(sac)) at Figure 5's entry of the task.", ""] + _figure(results, "7", figures_dir)
            if abl else ["No entry has run yet.", ""])
    out += ["### Reproducing an entry", "",
            "On a GPU machine (one entry needs one machine hold; a split entry one per program):", "",
            "```", "python -m experiments.campaign run ENTRY --out OUT --detach   # OUT/ENTRY/ grows as it runs",
            "python -m experiments.campaign merge OUT/ENTRY                  # into docs/results/campaign/ENTRY/",
            "python -m experiments.campaign page                             # redraws this section", "```"]
    return "\n".join(out)


def _figure(results: str, fig: str, figures_dir: str) -> List[str]:
    path = draw(results, fig, os.path.join(figures_dir, f"figure{fig}.png"))
    if not path:
        return []
    rel = os.path.relpath(path, "docs")
    return [f"![Figure {fig}'s analogue: mean ± 1 std over 5 seeds]({rel})", ""]


def write(doc: str, block: str) -> None:
    """Replace the text between :data:`BEGIN` and :data:`END` in ``doc`` by ``block``
    (ValueError if the markers are missing)."""
    with open(doc) as f:
        text = f.read()
    if BEGIN not in text or END not in text:
        raise ValueError(f"{doc}: no '{BEGIN}' ... '{END}' lines to write the campaign between")
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    tmp = doc + ".tmp"
    with open(tmp, "w") as f:
        f.write(head + BEGIN + "\n" + block + "\n" + END + tail)
    os.replace(tmp, doc)


def readme_table(results: str = store.RESULTS, reps: int = 2000) -> str:
    """The README's results table: per merged task, the final mean of each method of its
    figure, P(foda > sac) and the verdict (Figure 5, 6 and A1 entries)."""
    lines = ["| figure | task | steps | sac | lfiw | remert / remern | foda | P(foda > sac) | paper | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for e in manifest.ENTRIES.values():
        s = entry_summary(results, e, reps) if e.figure != "7" else None
        if not s:
            continue
        f = s["final"]
        mean = lambda v: f"{np.mean(f[v]):.{3 if e.metric == 'eval_success' else 0}f}" if v in f else "-"
        third = "remern" if "remern" in f else "remert"
        v = verdict(list(s["pois"].values()))
        lines.append(f"| {e.figure} | {e.task} | {s['step']:,} | {mean('sac')} | {mean('lfiw')} | {mean(third)} | "
                     f"{mean('foda')} | {_fmt_poi(s['pois']['sac']) if 'sac' in s['pois'] else '-'} | "
                     f"{CLAIMS[e.figure]} | {v if s['step'] >= e.steps else 'provisional: ' + v} |")
    return "\n".join(lines)
