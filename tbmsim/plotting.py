"""Figures of one episode: its geology (the paper's Fig. 3) and its record under a policy
(Fig. 11). Written to PNG with matplotlib's non-interactive backend."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from tbmsim.evaluation import EpisodeRecord  # noqa: E402
from tbmsim.geology import Geology  # noqa: E402

__all__ = ["plot_geology", "plot_episode"]


def plot_geology(geology: Geology, path: str | Path, title: str | None = None) -> Path:
    """Jv, UCS, FPI_blocky, thrust, penetration and blocky-broken cutters per stroke."""
    strokes = np.arange(len(geology))
    broken = np.array([len(b) for b in geology.blocky_broken])
    rows = [
        (geology.jv, "Jv [joints/m³]"),
        (geology.ucs, "UCS [MPa]"),
        (geology.fpi, "FPI blocky\n[kN/m/mm/rot]"),
        (geology.thrust, "thrust [kN]"),
        (geology.penetration, "penetration\n[mm/rot]"),
    ]
    fig, axes = plt.subplots(len(rows) + 1, 1, figsize=(10, 11), sharex=True)
    for ax, (values, label) in zip(axes, rows, strict=False):
        ax.plot(strokes, values, lw=0.9, color="k")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[2].set_yscale("log")
    axes[4].set_yscale("log")
    axes[-1].bar(strokes, broken, width=1.0, color="tab:red")
    axes[-1].set_ylabel("cutters broken\nby blocky rock")
    axes[-1].set_xlabel("stroke")
    fig.suptitle(title or f"Generated geology of one episode ({len(geology)} strokes)")
    fig.tight_layout()
    return _save(fig, path)


def plot_episode(
    record: EpisodeRecord,
    path: str | Path,
    title: str | None = None,
    strokes: tuple[int, int] | None = None,
) -> Path:
    """Cutter life per position, moves and replacements per stroke, and reward per stroke."""
    n_s, n = record.rewards.shape[0], record.life.shape[1]
    lo, hi = strokes or (0, n_s)
    lo, hi = max(0, lo), min(n_s, hi)
    x = np.arange(lo, hi)
    fig = plt.figure(figsize=(12, 10))
    grid = fig.add_gridspec(4, 2, width_ratios=[5, 1], hspace=0.35, wspace=0.05)
    ax_life = fig.add_subplot(grid[0, 0])
    colours = plt.cm.viridis(np.linspace(0, 1, n))
    for i in range(n):
        ax_life.plot(x, record.life[lo:hi, i], color=colours[i], lw=0.7)
    ax_life.set_ylabel("cutter life [-]")
    ax_life.set_ylim(-0.02, 1.02)
    sm = plt.cm.ScalarMappable(cmap="viridis", norm=plt.Normalize(0, n - 1))
    # The colour bar gets the side column so the life panel lines up with the rows below.
    bar_holder = fig.add_subplot(grid[0, 1])
    bar_holder.axis("off")
    fig.colorbar(sm, ax=bar_holder, label="cutter position (0 = centre)", fraction=0.4)

    moved_count = np.array([len(m) for m in record.moved[lo:hi]])
    replaced_count = np.array([len(r) for r in record.replaced[lo:hi]])
    for row, (counts, per_cutter_lists, label, colour) in enumerate(
        (
            (moved_count, record.moved, "moved cutters", "tab:orange"),
            (replaced_count, record.replaced, "replaced cutters", "tab:blue"),
        ),
        start=1,
    ):
        ax = fig.add_subplot(grid[row, 0], sharex=ax_life)
        ax.vlines(x, 0, counts, color=colour, lw=1.0)
        ax.set_ylabel(f"{label}\nper stroke")
        hist_ax = fig.add_subplot(grid[row, 1])
        positions = np.concatenate(
            [np.asarray(c, dtype=int) for c in per_cutter_lists[lo:hi]] or [np.empty(0, int)]
        )
        hist_ax.barh(np.arange(n), np.bincount(positions, minlength=n), color=colour)
        hist_ax.set_xlabel("count")
        hist_ax.set_ylabel("cutter position")
        hist_ax.yaxis.set_label_position("right")

    ax_r = fig.add_subplot(grid[3, 0], sharex=ax_life)
    ax_r.plot(x, record.rewards[lo:hi], color="k", lw=0.8)
    ax_r.set_ylabel("reward per stroke [-]")
    ax_r.set_xlabel("stroke")
    ax_r.set_ylim(-1.05, 1.05)
    ax_total = fig.add_subplot(grid[3, 1])
    ax_total.bar([0], [record.rewards[lo:hi].sum()], color="k")
    ax_total.set_xticks([0], ["total"])
    ax_total.set_ylabel(
        "episode reward" if (lo, hi) == (0, n_s) else f"reward, strokes {lo}-{hi - 1}"
    )
    ax_total.yaxis.set_label_position("right")
    fig.suptitle(title or f"Episode seed {record.seed}: total reward {record.total_reward:.1f}")
    return _save(fig, path)


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
