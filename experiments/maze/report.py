"""Summary numbers and the Markdown tables of the maze experiment."""

from __future__ import annotations

import dataclasses

import numpy as np

from experiments.maze.learners import LEARNERS
from experiments.maze.variants import LABELS, VARIANTS

# Section 6.1: FoDA's TV distance is this much below (c) on-policy and (b)
# buffer after 20 and 80 iterations.
PAPER_REDUCTION = {20: dict(vs_on=0.75, vs_buffer=0.96),
                   80: dict(vs_on=0.486, vs_buffer=0.873)}
TV_NAMES = ("buffer", "on_policy") + tuple(VARIANTS) + ("noise_floor",)
# A variant "stays at or below on-policy" at an iteration when its seed-mean
# TV exceeds on-policy's by at most this (float round-off of exact TVs).
TIE = 1e-7
CURVE_POINTS = (10, 20, 40, 60, 80, 99)
# Below this TV there is no distribution shift left to correct.
NO_SHIFT = 1e-9


def _mean_std(x) -> list:
    """[mean, std] of a sequence, as floats."""
    x = np.asarray(x, np.float64)
    return [float(x.mean()), float(x.std())]


def _returns(curves) -> dict:
    """learner -> {at: {iteration: [mean, std]}, auc: [mean, std]}."""
    out = {}
    for name, r in curves.items():
        pts = [k for k in CURVE_POINTS if k < r.shape[1]]
        out[name] = dict(at={str(k): _mean_std(r[:, k]) for k in pts},
                         auc=_mean_std(r.mean(1)))
    return out


def _reduction(tv_foda, tv_ref):
    """1 - tv_foda / tv_ref, or None where tv_ref is (numerically) zero."""
    return None if tv_ref < NO_SHIFT else 1.0 - tv_foda / tv_ref


def _fig4(fig4) -> tuple:
    """TV statistics and FoDA's reductions per version and iteration."""
    stats, red = {}, {}
    for k, versions in fig4.items():
        for version, runs in versions.items():
            tv = {n: [r["tv"][n] for r in runs] for n in TV_NAMES
                  if n in runs[0]["tv"]}
            stats.setdefault(version, {})[str(k)] = {
                n: dict(mean=_mean_std(v)[0], std=_mean_std(v)[1],
                        seed0=v[0]) for n, v in tv.items()}
            stats[version][str(k)]["scale"] = {
                n: dict(eta=float(np.mean([r["eta"][n][0] for r in runs])),
                        b=float(np.mean([r["eta"][n][1] for r in runs])),
                        size=float(np.mean([r["eta"][n][2] for r in runs])))
                for n in VARIANTS}
            m = {n: float(np.mean(v)) for n, v in tv.items()}
            red.setdefault(version, {})[str(k)] = dict(
                vs_on=_reduction(m["foda"], m["on_policy"]),
                vs_buffer=_reduction(m["foda"], m["buffer"]),
                seeds_foda_below_on=int(sum(
                    f < o for f, o in zip(tv["foda"], tv["on_policy"]))))
    return stats, red


def _sensitivity(sens) -> list:
    """Per (kappa, n_updates): AUC mean and standard error per learner."""
    rows = []
    for kappa, n_updates, curves in sens:
        auc = {n: c.mean(1) for n, c in curves.items()}
        rows.append(dict(
            kappa=kappa, n_updates=n_updates, n_seeds=len(auc["buffer"]),
            auc={n: [float(a.mean()), float(a.std(ddof=1) / np.sqrt(len(a)))]
                 for n, a in auc.items()},
            ranking=sorted(auc, key=lambda n: -auc[n].mean())))
    return rows


def _curve_summary(curves_tv, iterations) -> dict:
    """Per version and name: the seed-mean TV curve, its std, and the
    criterion of docs/maze.md (iterations where the variant is above
    on-policy, beyond TIE for exact and beyond the noise floor for sampled;
    iterations k >= 1 where it is not below the buffer)."""
    out = {}
    for version, per_name in curves_tv.items():
        mean = {n: np.nanmean(a, 0) for n, a in per_name.items()}
        slack = (TIE if version == "exact"
                 else mean.get("noise_floor", np.zeros(len(iterations))))
        rows = {}
        for name, m in mean.items():
            above_on = m > mean["on_policy"] + slack
            not_below_buf = (m >= mean["buffer"]) & (np.asarray(iterations) > 0)
            rows[name] = dict(
                mean=[float(x) for x in m],
                std=[float(x) for x in np.nanstd(per_name[name], 0)],
                above_on=[int(k) for k, a in zip(iterations, above_on) if a],
                not_below_buffer=[int(k) for k, a in
                                  zip(iterations, not_below_buf) if a])
        out[version] = rows
    return dict(iterations=[int(k) for k in iterations], **out)


def summarise(maze, rcfg, curves, fig4, sweeps, sens, optimum, quick,
              seconds, curves_tv) -> dict:
    """All reported numbers as a JSON-serialisable dict."""
    stats, red = _fig4(fig4)
    cfg = dataclasses.asdict(rcfg)
    cfg["kappas"] = [float(k) for k in rcfg.kappas]
    return dict(
        quick=quick, seconds=seconds, optimum=optimum,
        maze=dict(layout=list(maze.layout), n_states=maze.n_states,
                  gamma=maze.gamma, step_penalty=maze.step_penalty,
                  exit_reward=maze.exit_reward),
        config=cfg, returns=_returns(curves), tv=stats, reductions=red,
        paper={str(k): v for k, v in PAPER_REDUCTION.items()},
        sweeps={label: dict(kappas=[float(x) for x in s["kappas"]],
                            tv_pred=[float(x) for x in s["tv_pred"]],
                            tv_on=[float(x) for x in s["tv_on"]],
                            slope_pred=s["slope_pred"], slope_on=s["slope_on"])
                for label, s in sweeps.items()},
        sensitivity=_sensitivity(sens),
        curves=_curve_summary(curves_tv, rcfg.curve_iterations))


def _pct(x) -> str:
    """A reduction as a percentage ('n/a' where undefined)."""
    return "n/a (TV ≈ 0)" if x is None else f"{100 * x:.1f}%"


def _num(x) -> str:
    """A distance: 4 decimals, or scientific notation when small."""
    return "0" if x == 0 else (f"{x:.4f}" if abs(x) >= 1e-3 else f"{x:.1e}")


def _returns_table(s) -> list:
    """Markdown lines: returns at a few iterations and the mean over all."""
    first = next(iter(s["returns"].values()))
    pts = list(first["at"])
    lines = ["| learner | " + " | ".join(f"k={k}" for k in pts)
             + " | mean over all k |",
             "|---" * (len(pts) + 2) + "|"]
    for name, r in s["returns"].items():
        cells = [f"{m:.2f} ± {sd:.2f}" for m, sd in r["at"].values()]
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {r['auc'][0]:.2f} ± {r['auc'][1]:.2f} |")
    return lines


def _tv_table(s) -> list:
    """Markdown lines: TV(d, d_post) and FoDA's reductions vs the paper's."""
    lines = ["| iteration | version | buffer | on-policy | FoDA | FoDA below "
             "on-policy (paper) | FoDA below buffer (paper) | seeds with "
             "FoDA < on-policy |", "|---" * 8 + "|"]
    for version, per_k in s["tv"].items():
        for k, st in per_k.items():
            r = s["reductions"][version][k]
            p = s["paper"].get(k)
            extra = "" if p else " (extra)"
            pon = _pct(p["vs_on"]) if p else "–"
            pbuf = _pct(p["vs_buffer"]) if p else "–"
            cells = [f"{_num(st[n]['mean'])} ± {_num(st[n]['std'])}"
                     for n in ("buffer", "on_policy", "foda")]
            n_seeds = s["config"]["seeds"]
            lines.append(
                f"| {k}{extra} | {version} | " + " | ".join(cells)
                + f" | {_pct(r['vs_on'])} ({pon}) | {_pct(r['vs_buffer'])} "
                  f"({pbuf}) | {r['seeds_foda_below_on']}/{n_seeds} |")
    return lines


def _variants_table(s) -> list:
    """Markdown lines: TV(d, d_post) of every FoDA weight at iterations 20
    and 80 (mean ± std over seeds), the size mean |f - 1| of its
    reweighting, and the curve criterion."""
    ks = [k for k in ("20", "80") if k in s["tv"]["exact"]]
    head = ["d"]
    for k in ks:
        head += [f"k={k} exact", f"k={k} sampled", f"k={k} mean abs(f-1)"]
    head += ["iterations above on-policy", "iterations not below buffer"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    curves = s["curves"]
    for name in ("buffer", "on_policy") + tuple(VARIANTS) + ("noise_floor",):
        cells = [LABELS.get(name, name.replace("_", " "))]
        for k in ks:
            for version in ("exact", "sampled"):
                st = s["tv"][version][k].get(name)
                cells.append("–" if st is None else
                             f"{_num(st['mean'])} ± {_num(st['std'])}")
            sc = s["tv"]["sampled"][k]["scale"].get(name)
            cells.append("–" if sc is None else _num(sc["size"]))
        version = "exact" if name in curves["exact"] else "sampled"
        row = curves[version].get(name)
        if row is None or name in ("buffer", "on_policy", "noise_floor"):
            cells += ["–", "–"]
        else:
            tag = "" if version == "exact" else " (sampled)"
            cells += [(", ".join(map(str, row["above_on"])) or "none") + tag,
                      ", ".join(map(str, row["not_below_buffer"])) or "none"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _sweep_table(s) -> list:
    """Markdown lines: the exact kappa sweep and its fitted slopes."""
    lines = ["| snapshot | kappa range | slope of TV(prediction, post) | "
             "slope of TV(on-policy, post) | TV(pred) at min kappa | TV(on) "
             "at min kappa |", "|---" * 6 + "|"]
    for label, sw in s["sweeps"].items():
        lines.append(
            f"| {label} | {sw['kappas'][0]:g} – {sw['kappas'][-1]:g} "
            f"({len(sw['kappas'])} points) | {sw['slope_pred']:.3f} | "
            f"{sw['slope_on']:.3f} | {sw['tv_pred'][0]:.2e} | "
            f"{sw['tv_on'][0]:.2e} |")
    return lines


def _sensitivity_table(s) -> list:
    """Markdown lines: mean return over 100 iterations per configuration."""
    if not s["sensitivity"]:
        return ["(not run in --quick mode)"]
    lines = ["| kappa | n_updates | " + " | ".join(LEARNERS)
             + " | ranking (best first) |", "|---" * (len(LEARNERS) + 3) + "|"]
    for row in s["sensitivity"]:
        cells = [f"{row['auc'][n][0]:.2f} ± {row['auc'][n][1]:.2f}"
                 for n in LEARNERS]
        lines.append(f"| {row['kappa']:g} | {row['n_updates']:g} | "
                     + " | ".join(cells) + " | " + " > ".join(row["ranking"])
                     + " |")
    return lines


def markdown(s) -> str:
    """The results.md text."""
    c = s["config"]
    lc = c["learner"]
    lines = [
        "# Maze MDP results" + (" (--quick)" if s["quick"] else ""), "",
        f"{s['maze']['n_states']} transient states, gamma = "
        f"{s['maze']['gamma']}, step reward {s['maze']['step_penalty']}, "
        f"exit reward {s['maze']['exit_reward']}, optimal return "
        f"{s['optimum']:.2f}.  Learners: kappa = {lc['kappa']}, "
        f"{lc['n_episodes']} episodes of {lc['horizon']} steps at most per "
        f"iteration, {lc['n_iterations']} iterations, {lc['n_sweeps']} "
        f"sweep(s) of {lc['n_updates']:g} expected updates (lr {lc['lr']}); "
        f"{c['seeds']} seeds; {c['n_eval']} evaluation episodes per rollout "
        f"set; Figure 4 snapshots from the {c['snapshot_learner']} learner.  "
        f"Run time {s['seconds']:.0f} s.", "",
        "## Figure 2: exact expected return of pi_k (mean ± std over seeds)",
        "", *_returns_table(s), "",
        "## Figure 4: TV(d, d_post) of state visitation (mean ± std over "
        "seeds)", "", *_tv_table(s), "",
        "### FoDA weight variants (TV to d_post, mean ± std over seeds)", "",
        f"Curve criterion over iterations {s['curves']['iterations']}: "
        "seed-mean TV above on-policy's (exact: by more than "
        f"{TIE:g}; sampled: by more than the noise floor), and not below "
        "the buffer's (k >= 1).", "", *_variants_table(s), "",
        "## Exact mode: Theorem 5.2 over kappa (discounted, state-action)", "",
        *_sweep_table(s), "",
        "## Sensitivity: mean return over all iterations ± standard error",
        "", *_sensitivity_table(s), ""]
    return "\n".join(lines)
