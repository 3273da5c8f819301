"""Learning figures from run folders: learning paths of one algorithm (the paper's Fig. 7), the
best path of each algorithm side by side (Fig. 8) and one run's training status (Fig. 9).

The x axis is training episodes: timesteps divided by the run's strokes per episode, as in the
paper. Rewards are validation rewards: the deterministic policy on the validation seeds.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from trainer.report.artifacts import Artifact, safe_name, save
from trainer.report.sources import LearningPath, Run, read_tensorboard

__all__ = ["learning_paths", "best_paths", "training_status", "PATH_COLUMNS", "STATUS_COLUMNS"]

PATH_COLUMNS = ["algorithm", "run", "path", "timesteps", "episodes", "mean_reward", "std_reward"]
STATUS_COLUMNS = ["series", "source", "timesteps", "episodes", "value"]

# Validation columns of Fig. 9's middle panel: label, colour.
CUTTER_SERIES = {
    "broken_per_stroke": ("broken (life 0 after the action)", "tab:red"),
    "replaced_per_stroke": ("replaced", "tab:blue"),
    "moved_per_stroke": ("moved", "tab:orange"),
}


def _reward_label(strokes: set[int]) -> str:
    if len(strokes) == 1:
        return f"validation reward\n[per episode, max {next(iter(strokes))}]"
    return "validation reward\n[per episode]"


def _path_table(algorithm: str, run: Run, path: LearningPath) -> pd.DataFrame:
    history = path.history
    return pd.DataFrame({
        "algorithm": algorithm,
        "run": run.name,
        "path": path.label,
        "timesteps": history["timesteps"],
        "episodes": history["timesteps"] / run.strokes_per_episode,
        "mean_reward": history["mean_reward"],
        "std_reward": history.get("std_reward", pd.Series(np.nan, index=history.index)),
    }, columns=PATH_COLUMNS)


def _by_algorithm(runs: list[Run]) -> dict[str, list[tuple[Run, LearningPath]]]:
    groups: dict[str, list[tuple[Run, LearningPath]]] = defaultdict(list)
    for run in runs:
        for path in run.agents:
            groups[run.algorithm].append((run, path))
    return dict(sorted(groups.items()))


def learning_paths(runs: list[Run], out: Path) -> list[Artifact]:
    """Fig. 7: every learning path of each algorithm, the best one drawn on top."""
    artifacts = []
    for algorithm, members in _by_algorithm(runs).items():
        fig, ax = plt.subplots(figsize=(9, 5))
        best_run, best_path = max(members, key=lambda m: m[1].best_reward)
        tables = []
        colours = plt.cm.tab20(np.linspace(0, 1, max(len(members), 2)))
        for colour, (run, path) in zip(colours, members, strict=False):
            table = _path_table(algorithm, run, path)
            tables.append(table)
            is_best = path is best_path
            ax.plot(table["episodes"], table["mean_reward"], marker="o", ms=3,
                    lw=2.2 if is_best else 0.9, alpha=1.0 if is_best else 0.6,
                    color="k" if is_best else colour,
                    label=f"{path.label} (best {path.best_reward:.1f})")
        ax.set_xlabel("training episodes [-]")
        ax.set_ylabel(_reward_label({r.strokes_per_episode for r, _ in members}))
        title = f"{algorithm}: learning paths of {len(members)} agent(s)"
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if len(members) <= 20:
            ax.legend(fontsize=7, loc="best")
        fig.tight_layout()
        artifacts.append(save(
            fig, pd.concat(tables, ignore_index=True), out,
            f"fig07-learning-paths-{safe_name(algorithm)}",
            section="Fig. 7: learning paths of one algorithm",
            title=title,
            caption=f"Validation reward of every {algorithm} agent against training episodes; "
            f"the best ({best_path.label}, {best_path.best_reward:.1f}) in black.",
            source=", ".join(sorted({str(r.folder) for r, _ in members})),
        ))
    return artifacts


def best_paths(runs: list[Run], out: Path) -> list[Artifact]:
    """Fig. 8: the best learning path of each algorithm, one panel each, same reward axis."""
    groups = _by_algorithm(runs)
    if not groups:
        return []
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups) + 1, 4.5), sharey=True,
                             squeeze=False)
    tables = []
    for ax, (algorithm, members) in zip(axes[0], groups.items(), strict=True):
        run, path = max(members, key=lambda m: m[1].best_reward)
        table = _path_table(algorithm, run, path)
        tables.append(table)
        ax.plot(table["episodes"], table["mean_reward"], color="k", marker="o", ms=3)
        std = table["std_reward"].fillna(0.0)
        ax.fill_between(table["episodes"], table["mean_reward"] - std,
                        table["mean_reward"] + std, color="tab:blue", alpha=0.25,
                        label="± std over validation episodes")
        ax.set_title(f"{algorithm}: {path.label}\nbest {path.best_reward:.1f}", fontsize=9)
        ax.set_xlabel("training episodes [-]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(_reward_label({r.strokes_per_episode for r in runs}))
    axes[0][0].legend(fontsize=7, loc="lower right")
    title = "Best learning path of each algorithm"
    fig.suptitle(title)
    fig.tight_layout()
    return [save(
        fig, pd.concat(tables, ignore_index=True), out, "fig08-best-runs",
        section="Fig. 8: the best run of each algorithm",
        title=title,
        caption="For each algorithm the agent with the highest validation reward: its reward "
        "(mean ± std over the validation episodes) against training episodes.",
        source=", ".join(str(r.folder) for r in runs),
    )]


def _status_table(run: Run) -> pd.DataFrame:
    history = run.kept.history
    origin = "tensorboard" if run.kept.from_tensorboard else "validation.csv"
    rows = []
    for column in ("mean_reward", "std_reward", *CUTTER_SERIES):
        if column in history.columns:
            rows.append(pd.DataFrame({"series": f"validation/{column}", "source": origin,
                                      "timesteps": history["timesteps"],
                                      "value": history[column]}))
    scalars = read_tensorboard(run.kept.tensorboard)
    if len(scalars):
        wanted = scalars[scalars["tag"].str.contains("loss") |
                         (scalars["tag"] == "rollout/ep_rew_mean")]
        rows.append(pd.DataFrame({"series": wanted["tag"], "source": "tensorboard",
                                  "timesteps": wanted["timesteps"], "value": wanted["value"]}))
    table = pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=STATUS_COLUMNS)
    table["episodes"] = table["timesteps"] / run.strokes_per_episode
    return table[STATUS_COLUMNS]


def training_status(run: Run, out: Path) -> Artifact:
    """Fig. 9: reward, cutters per stroke and the losses of one run against training episodes."""
    table = _status_table(run)

    def series(name: str) -> pd.DataFrame:
        return table[table["series"] == name].sort_values("timesteps")

    fig, (ax_r, ax_c, ax_l) = plt.subplots(3, 1, figsize=(9, 10), sharex=True)
    mean, std = series("validation/mean_reward"), series("validation/std_reward")
    ax_r.plot(mean["episodes"], mean["value"], color="k", marker="o", ms=3,
              label="validation (deterministic)")
    if len(std) == len(mean):
        ax_r.fill_between(mean["episodes"], mean["value"].to_numpy() - std["value"].to_numpy(),
                          mean["value"].to_numpy() + std["value"].to_numpy(), color="k",
                          alpha=0.15, label="± std (validation)")
    train_reward = series("rollout/ep_rew_mean")
    if len(train_reward):
        ax_r.plot(train_reward["episodes"], train_reward["value"], color="tab:green",
                  marker=".", label="training episodes (with exploration)")
    ax_r.set_ylabel(f"reward\n[per episode, max {run.strokes_per_episode}]")
    ax_r.legend(fontsize=8)
    ax_r.grid(alpha=0.3)
    for column, (label, colour) in CUTTER_SERIES.items():
        values = series(f"validation/{column}")
        if len(values):
            ax_c.plot(values["episodes"], values["value"], color=colour, marker="o", ms=3,
                      label=label)
    ax_c.set_ylabel("cutters per stroke [-]")
    ax_c.legend(fontsize=8)
    ax_c.grid(alpha=0.3)
    losses = sorted(t for t in table["series"].unique() if "loss" in t)
    for name in losses:
        values = series(name)
        ax_l.plot(values["episodes"], values["value"], marker=".", label=name)
    if losses:
        ax_l.legend(fontsize=8)
        loss_values = table[table["series"].isin(losses)]["value"]
        if (loss_values > 0).all():
            ax_l.set_yscale("log")
    else:
        ax_l.text(0.5, 0.5, "no loss scalars in the run's TensorBoard logs",
                  transform=ax_l.transAxes, ha="center", va="center")
    ax_l.set_ylabel("training loss\n[algorithm's own units]")
    ax_l.set_xlabel("training episodes [-]")
    ax_l.grid(alpha=0.3)
    title = f"Training status of {run.name} ({run.algorithm})"
    fig.suptitle(title)
    fig.tight_layout()
    return save(
        fig, table, out, f"fig09-training-status-{safe_name(run.name)}",
        section="Fig. 9: training status of one run",
        title=title,
        caption="Top: validation reward (and the mean training-episode reward from TensorBoard); "
        "middle: broken, replaced and moved cutters per stroke in validation; bottom: the "
        "training losses logged to TensorBoard; all against training episodes.",
        source=f"{run.folder}/"
        f"{'tensorboard' if run.kept.from_tensorboard else 'validation.csv'}, "
        f"{run.kept.tensorboard or 'no TensorBoard logs'}",
    )
