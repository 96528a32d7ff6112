"""Matplotlib (Agg) figures of the maze experiment."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments.maze import tabular as tb  # noqa: E402

LABELS = {
    "buffer": "buffer distribution",
    "on_policy": "on-policy distribution",
    "post_update": "post-update distribution",
    "foda": "FoDA-adjusted (extra)",
}
COLOURS = {"buffer": "tab:blue", "on_policy": "tab:orange",
           "post_update": "tab:green", "foda": "tab:red"}


def plot_maze(maze, path):
    """The maze layout (Figure 1 analogue): walls, start, exit."""
    fig, ax = plt.subplots(figsize=(3.6, 3.6))
    walls = np.array([[ch == "#" for ch in row] for row in maze.layout], float)
    ax.imshow(walls, cmap="Greys", vmin=0, vmax=1.3)
    _mark_start_exit(ax, maze)
    ax.set_title(f"Maze ({maze.shape[0]}x{maze.shape[1]}), "
                 f"shortest path {tb.shortest_path_length(maze)} steps")
    _grid_ticks(ax, maze)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _grid_ticks(ax, maze):
    """Cell boundary lines, no ticks."""
    rows, cols = maze.shape
    ax.hlines(np.arange(-0.5, rows), -0.5, cols - 0.5, color="0.75",
              linewidth=0.5)
    ax.vlines(np.arange(-0.5, cols), -0.5, rows - 0.5, color="0.75",
              linewidth=0.5)
    ax.set_xticks([])
    ax.set_yticks([])


def _mark_start_exit(ax, maze):
    """Writes S and E into the start and exit cells."""
    r, c = maze.cells[maze.start]
    ax.text(c, r, "S", ha="center", va="center", color="tab:green",
            fontweight="bold")
    r, c = maze.exit_cell
    ax.text(c, r, "E", ha="center", va="center", color="tab:red",
            fontweight="bold")


def plot_learning_curves(curves: dict, optimum: float, path, title):
    """Figure 2: return vs iteration, mean line and +-1 std band over seeds.

    curves: learner -> [n_seeds, n_iterations] exact expected returns.
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, r in curves.items():
        x = np.arange(r.shape[1])
        mean, std = r.mean(0), r.std(0)
        ax.plot(x, mean, color=COLOURS[name], label=LABELS[name])
        ax.fill_between(x, mean - std, mean + std, color=COLOURS[name],
                        alpha=0.18, linewidth=0)
    ax.axhline(optimum, color="k", linestyle="--", linewidth=0.8,
               label="optimal return")
    ax.set_xlabel("iteration k")
    ax.set_ylabel("expected episode return of $\\pi_k$ (exact)")
    ax.set_title(title)
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_heatmaps(maze, rows: dict, path, title):
    """Figure 4: per snapshot row, d_post and |d - d_post| for three d.

    rows: iteration -> dict of [S] state distributions (keys post, buffer,
    on_policy, foda) and tv (name -> total variation).
    """
    names = ("buffer", "on_policy", "foda")
    heads = ("(b) |buffer - post|", "(c) |on-policy - post|",
             "(d) |FoDA - post|")
    fig, axes = plt.subplots(len(rows), 4, figsize=(14, 3.3 * len(rows)),
                             squeeze=False, layout="constrained")
    for i, (k, dists) in enumerate(rows.items()):
        _heat(axes[i, 0], maze, dists["post"], "viridis", None,
              f"iteration {k}\n(a) $d_{{post}}$, visitation of "
              "$\\pi_{k+1}$")
        diffs = [np.abs(dists[n] - dists["post"]) for n in names]
        vmax = max(float(x.max()) for x in diffs) or 1e-12
        for j, (n, h, x) in enumerate(zip(names, heads, diffs), start=1):
            im = _heat(axes[i, j], maze, x, "magma_r", vmax,
                       f"{h}\nTV = {_fmt(dists['tv'][n])}")
        fig.colorbar(im, ax=list(axes[i, 1:]), fraction=0.02, pad=0.01,
                     label="$|d(s) - d_{post}(s)|$")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x):
    """A distance with 4 decimals, or in scientific notation when small."""
    return f"{x:.4f}" if x >= 1e-3 or x == 0 else f"{x:.1e}"


def _heat(ax, maze, v, cmap, vmax, title):
    """One heatmap of a per-state vector on the grid (walls grey)."""
    img = np.ma.masked_invalid(tb.grid_values(maze, v))
    cm = plt.get_cmap(cmap).with_extremes(bad="0.55")
    im = ax.imshow(img, cmap=cm, vmin=0, vmax=vmax)
    if vmax is None:
        plt.colorbar(im, ax=ax, fraction=0.046, pad=0.02,
                     label="$d_{post}(s)$")
    _mark_start_exit(ax, maze)
    _grid_ticks(ax, maze)
    ax.set_title(title, fontsize=9)
    return im


def plot_kappa_sweep(sweeps: dict, kappa_learner: float, path):
    """Exact mode: log-log TV(prediction, post) and TV(on-policy, post).

    sweeps: label -> dict(kappas, tv_pred, tv_on, slope_pred, slope_on).
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for (label, s), c in zip(sweeps.items(), ("tab:red", "tab:purple")):
        ax.loglog(s["kappas"], s["tv_on"], "o--", color=c, markersize=3,
                  label=f"{label}: TV(on-policy, post), slope "
                        f"{s['slope_on']:.2f}")
        ax.loglog(s["kappas"], s["tv_pred"], "s-", color=c, markersize=3,
                  label=f"{label}: TV(Thm 5.2 prediction, post), slope "
                        f"{s['slope_pred']:.2f}")
    ax.axvline(kappa_learner, color="0.5", linewidth=0.8, linestyle=":",
               label=f"learner's kappa = {kappa_learner:g}")
    ax.set_xlabel("kappa (KL coefficient of Eq. 8)")
    ax.set_ylabel("total variation to $d^{\\pi_{k+1}}$ (state-action)")
    ax.set_title("Exact: first-order prediction vs on-policy error")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# The panels of the TV-over-iterations figure: (title, version, names).
CURVE_PANELS = (
    ("(a) deployed weights, exact", "exact",
     ("foda", "exact_paper", "tilde_learned_paper", "tilde_true_paper")),
    ("(b) the authors' code form, sampled", "sampled",
     ("tilde_learned_code", "tilde_true_code", "noise_floor")),
    ("(c) corrected candidates, exact", "exact",
     ("td_learned_kappa", "td_true_kappa", "td_learned_affine", "exact_fit",
      "logratio_unit")),
)
_REFERENCE = {"buffer": ("buffer", "tab:blue", "--"),
              "on_policy": ("on-policy", "k", "-"),
              "noise_floor": ("noise floor TV(on, on')", "0.5", ":")}


def _positive_stats(a):
    """(mean, min, max) over seeds (axis 0) of a [n_seeds, n] array, NaN
    where any seed's value is 0 or below (not drawable on a log axis)."""
    a = np.asarray(a, np.float64)
    drawable = (a > 0).all(0)
    out = (a.mean(0), a.min(0), a.max(0))
    return tuple(np.where(drawable, v, np.nan) for v in out)


def plot_tv_curves(curves_tv: dict, iterations, n_seeds: int, path):
    """TV(d, d_post) over iterations, one panel per group of FoDA weights.

    curves_tv: version -> name -> [n_seeds, len(iterations)].  Lines are seed
    means, bands the range over seeds; log y axis from 1e-7, where a TV of 0
    (at k = 0 the policy has not changed yet) is left out.
    """
    from experiments.maze.variants import LABELS

    x = np.asarray(iterations)
    fig, axes = plt.subplots(1, len(CURVE_PANELS), figsize=(16, 4.8),
                             sharey=True, layout="constrained")
    colours = plt.get_cmap("tab10").colors[1:]
    for ax, (title, version, names) in zip(axes, CURVE_PANELS):
        data = curves_tv[version]
        for name in ("buffer", "on_policy"):
            label, c, ls = _REFERENCE[name]
            ax.plot(x, _positive_stats(data[name])[0], color=c, linestyle=ls,
                    linewidth=1.2, label=label)
        for name, c in zip(names, colours):
            if name in _REFERENCE:
                label, c, ls = _REFERENCE[name]
            else:
                label, ls = LABELS[name], "-"
            mean, lo, hi = _positive_stats(data[name])
            ax.plot(x, mean, color=c, linestyle=ls, marker=".",
                    markersize=4, label=label)
            ax.fill_between(x, lo, hi, color=c, alpha=0.15, linewidth=0)
        ax.set_yscale("log")
        ax.set_ylim(1e-7, 2.0)
        ax.set_xlabel("iteration k")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="lower left")
    axes[0].set_ylabel("TV(d, $d_{post}$), state visitation")
    fig.suptitle("Distance of each training distribution to the post-update "
                 f"distribution ({n_seeds} seeds: line = mean, band = range "
                 "over seeds; FoDA learner's runs)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
