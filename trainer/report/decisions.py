"""What a trained model decides: the action map (the paper's Fig. 12) over held-out episodes
and the decisions of one episode over a stroke range (Fig. 10, and Fig. 11 via tbmsim).

Episodes run the checkpoint's deterministic policy on ``tbmsim.evaluation.TEST_SEED_BASE``
seeds by default (held out from training and model selection).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from tbmsim.actions import LEAVE, decode_targets
from tbmsim.checkpoint import Checkpoint
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import EpisodeRecord, run_episode
from trainer.evaluate import CheckpointPolicy
from trainer.report.artifacts import Artifact, safe_name, save
from trainer.report.sources import ReportError

__all__ = [
    "ACTION_MAP_COLUMNS",
    "DECISION_COLUMNS",
    "Episodes",
    "action_map",
    "adapted_perplexity",
    "episode_decisions",
    "run_episodes",
]

ACTION_MAP_COLUMNS = ["episode_seed", "stroke", "x", "y", "mean_life", "reward", "replaced",
                      "moved"]
DECISION_COLUMNS = ["stroke", "reward", "replaced", "moves", "wrong_moves"]


class _RecordingPolicy:
    """The checkpoint's policy, keeping every raw action vector it returns."""

    def __init__(self, checkpoint: Checkpoint) -> None:
        self.inner = CheckpointPolicy(checkpoint)
        self.name = self.inner.name
        self.actions: list[np.ndarray] = []

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        action = self.inner(observation)
        self.actions.append(np.asarray(action, dtype=np.float32).copy())
        return action


@dataclass
class Episodes:
    checkpoint: Checkpoint
    records: list[EpisodeRecord]
    actions: list[np.ndarray]
    """Per episode: (strokes, n*n) raw action vectors."""


def run_episodes(checkpoint: Checkpoint, episodes: int, seed: int) -> Episodes:
    env = CutterChangingEnv(config=checkpoint.site_config)
    records, actions = [], []
    for episode_seed in range(seed, seed + episodes):
        policy = _RecordingPolicy(checkpoint)
        record = run_episode(policy, env, episode_seed, keep_infos=True)
        records.append(record)
        actions.append(np.stack(policy.actions))
    return Episodes(checkpoint, records, actions)


def adapted_perplexity(samples: int) -> float:
    """t-SNE's usual 30, lowered for small samples: it must stay below the sample count and
    about a third of it keeps neighbourhoods meaningful."""
    return float(min(30.0, max(1.0, (samples - 1) / 3)))


def _features(actions: np.ndarray, n_cutters: int, kind: str) -> np.ndarray:
    if kind == "raw":
        return actions.astype(np.float64)
    # Targets are categories (leave, or a position); one-hot keeps t-SNE from reading them as
    # distances along the cutterhead.
    targets = np.stack([decode_targets(a, n_cutters) for a in actions])
    one_hot = np.zeros((len(actions), n_cutters, n_cutters + 1))
    rows, cutters = np.indices(targets.shape)
    one_hot[rows, cutters, np.where(targets == LEAVE, n_cutters, targets)] = 1.0
    return one_hot.reshape(len(actions), -1)


def _embed(features: np.ndarray, method: str, perplexity: float | None, seed: int) -> np.ndarray:
    if method == "umap":
        try:
            import umap
        except ImportError:
            raise ReportError("--embedding umap: the umap-learn package is not installed; "
                              "use --embedding tsne") from None
        neighbours = int(min(15, max(2, len(features) - 1)))
        return umap.UMAP(n_neighbors=neighbours, random_state=seed).fit_transform(features)
    from sklearn.manifold import TSNE

    value = adapted_perplexity(len(features)) if perplexity is None else perplexity
    if value >= len(features):
        raise ReportError(f"--perplexity {value:g}: must be below the number of points "
                          f"({len(features)})")
    return TSNE(n_components=2, perplexity=value, init="pca", random_state=seed).fit_transform(
        features)


def action_map(
    data: Episodes, out: Path, *, method: str = "tsne", features: str = "raw",
    perplexity: float | None = None, max_points: int = 2000, seed: int = 0,
) -> Artifact:
    """Fig. 12: the decisions of every stroke embedded in 2-D, in four colourings."""
    checkpoint = data.checkpoint
    n = checkpoint.n_cutters
    rows = []
    for record, actions in zip(data.records, data.actions, strict=True):
        for s in range(len(actions)):
            rows.append((record.seed, s, float(record.life[s].mean()), float(record.rewards[s]),
                         len(record.replaced[s]), len(record.moved[s])))
    table = pd.DataFrame(rows, columns=["episode_seed", "stroke", "mean_life", "reward",
                                        "replaced", "moved"])
    vectors = np.concatenate(data.actions)
    if len(table) > max_points:
        # A seeded subsample: t-SNE's cost grows with the square of the points.
        keep = np.sort(np.random.default_rng(seed).choice(len(table), max_points, replace=False))
        table, vectors = table.iloc[keep].reset_index(drop=True), vectors[keep]
    if len(table) < 5:
        raise ReportError(f"--episodes: only {len(table)} strokes to embed; the action map "
                          "needs at least 5")
    matrix = _features(vectors, n, features)
    # Identical decisions have no neighbourhoods to keep, and t-SNE's PCA start divides by
    # their zero variance (NaN, then a crash in its C code): one point at the origin says it.
    identical = len(np.unique(matrix, axis=0)) < 2
    xy = np.zeros((len(matrix), 2)) if identical else _embed(matrix, method, perplexity, seed)
    table.insert(2, "x", xy[:, 0])
    table.insert(3, "y", xy[:, 1])
    table = table[ACTION_MAP_COLUMNS]
    panels = [
        ("mean_life", "mean cutter life of the observed state [-]", "viridis"),
        ("reward", "reward of the stroke [-]", "coolwarm_r"),
        ("replaced", "replaced cutters in the stroke [-]", "magma_r"),
        ("moved", "moved cutters in the stroke [-]", "magma_r"),
    ]
    fig, axes = plt.subplots(2, 2, figsize=(11, 9.5))
    name = "t-SNE" if method == "tsne" else "UMAP"
    for ax, (column, label, cmap) in zip(axes.flat, panels, strict=True):
        if column in ("replaced", "moved"):
            # Counts start at 0 so that "no change" has the same colour in every map.
            limits = {"vmin": 0, "vmax": max(1, int(table[column].max()))}
        elif column == "reward":
            limits = {"vmin": -1, "vmax": 1}
        else:
            limits = {"vmin": 0, "vmax": 1}
        points = ax.scatter(table["x"], table["y"], c=table[column], cmap=cmap, s=9,
                            linewidths=0, **limits)
        fig.colorbar(points, ax=ax, label=label)
        ax.set_xlabel(f"{name} dimension 1 [-]")
        ax.set_ylabel(f"{name} dimension 2 [-]")
        ax.set_title(f"coloured by {label.split(' [')[0]}", fontsize=9)
    if identical:
        for ax in axes.flat:
            ax.text(0.5, 0.9, "all decisions identical: nothing to embed",
                    transform=ax.transAxes, ha="center")
    episodes = len(data.records)
    title = (f"Action map of {checkpoint.model_id} ({checkpoint.algorithm}): {len(table)} "
             f"decisions of {episodes} episode(s), {name} of the "
             f"{'raw action vectors' if features == 'raw' else 'decoded targets'}")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    seeds = [r.seed for r in data.records]
    used = adapted_perplexity(len(table)) if perplexity is None else perplexity
    extra = f", perplexity {used:.3g}" if method == "tsne" else ""
    return save(
        fig, table, out, f"fig12-action-map-{safe_name(checkpoint.model_id)}",
        section="Fig. 12: action map", title=title,
        caption=f"Every stroke's decision embedded in 2-D ({name}{extra}); similar decisions lie "
        "close together. Colours: mean life of the state the model saw, the stroke's reward, "
        "and how many cutters it replaced and moved.",
        source=f"{checkpoint.path}, seeds {seeds[0]}..{seeds[-1]}",
    )


def parse_strokes(text: str) -> tuple[int, int]:
    lo_text, sep, hi_text = text.partition(":")
    try:
        lo, hi = int(lo_text), int(hi_text)
    except ValueError:
        lo = hi = -1
    if not sep or lo < 0 or hi <= lo:
        raise ReportError(f"--strokes {text!r}: must be A:B with 0 <= A < B (strokes A..B-1)")
    return lo, hi


def _decision_table(record: EpisodeRecord, lo: int, hi: int) -> pd.DataFrame:
    n = record.life.shape[1]
    rows = []
    for s in range(lo, hi):
        info = record.infos[s] if record.infos else {}
        rows.append({
            "stroke": s,
            "reward": float(record.rewards[s]),
            "replaced": " ".join(map(str, record.replaced[s])),
            "moves": " ".join(f"{i}->{j}" for i, j in record.moves[s]),
            "wrong_moves": " ".join(map(str, info.get("wrong_moved", []))),
            **{f"life_{i}": float(record.life[s, i]) for i in range(n)},
        })
    return pd.DataFrame(rows)


def episode_decisions(
    data: Episodes, out: Path, strokes: tuple[int, int] | None
) -> list[Artifact]:
    """Fig. 10: life per cutter over a stroke range with the decisions marked, reward above;
    and Fig. 11 (tbmsim.plotting.plot_episode) of the same range."""
    from tbmsim.plotting import plot_episode

    checkpoint, record = data.checkpoint, data.records[0]
    n_s, n = record.rewards.shape[0], record.life.shape[1]
    lo, hi = strokes or (0, min(n_s, 100))
    if lo >= n_s:
        raise ReportError(f"--strokes {lo}:{hi}: the episode has only {n_s} strokes")
    hi = min(hi, n_s)
    table = _decision_table(record, lo, hi)
    fig, (ax_r, ax_h) = plt.subplots(2, 1, figsize=(12, 7.5), sharex=True,
                                     gridspec_kw={"height_ratios": [1, 3]})
    x = np.arange(lo, hi)
    ax_r.step(x, record.rewards[lo:hi], where="mid", color="k", lw=0.9)
    ax_r.set_ylabel("reward per\nstroke [-]")
    ax_r.set_ylim(-1.05, 1.05)
    ax_r.grid(alpha=0.3)
    image = ax_h.imshow(record.life[lo:hi].T, aspect="auto", origin="lower", cmap="RdYlGn",
                        vmin=0, vmax=1, extent=(lo - 0.5, hi - 0.5, -0.5, n - 0.5),
                        interpolation="nearest")
    fig.colorbar(image, ax=[ax_r, ax_h], label="cutter life before the stroke's action [-]",
                 fraction=0.03)
    # Markers shrink with the range so that the life colours stay readable under them.
    size = float(np.clip(1500 / (hi - lo), 4, 30))
    replaced = [(s, i) for s in range(lo, hi) for i in record.replaced[s]]
    if replaced:
        xs, ys = zip(*replaced, strict=True)
        ax_h.scatter(xs, ys, marker="x", color="tab:blue", s=size, lw=1, label="replaced")
    moves = np.array([(s, i, j) for s in range(lo, hi) for i, j in record.moves[s]])
    if len(moves):
        ax_h.vlines(moves[:, 0], moves[:, 1], moves[:, 2], color="tab:purple", lw=1)
        ax_h.scatter(moves[:, 0], moves[:, 1], marker="o", facecolors="none",
                     edgecolors="tab:purple", s=size, lw=1,
                     label="moved (circle: old position, line to the new one)")
        ax_h.scatter(moves[:, 0], moves[:, 2], marker="_", color="tab:purple", s=size)
    # Outward moves change nothing but are penalised as moves: an agent can be busy with them.
    wrong = [(s, i) for s in range(lo, hi) for i in record.infos[s]["wrong_moved"]]
    if wrong:
        xs, ys = zip(*wrong, strict=True)
        ax_h.scatter(xs, ys, marker="s", facecolors="none", edgecolors="0.25", s=size * 0.6,
                     lw=0.8, label="invalid outward move (no change, penalised as a move)")
    if replaced or len(moves) or wrong:
        ax_h.legend(fontsize=8, loc="upper right", framealpha=0.9)
    ax_h.set_xlabel("stroke [-] (one stroke = "
                    f"{checkpoint.site_config.stroke_length:g} m of advance)")
    ax_h.set_ylabel("cutter position [-]\n(0 = centre)")
    title = (f"Decisions of {checkpoint.model_id} ({checkpoint.algorithm}) in strokes {lo}-"
             f"{hi - 1} of episode seed {record.seed}: reward {record.rewards[lo:hi].sum():.1f} "
             f"of {hi - lo}")
    fig.suptitle(title, fontsize=10)
    stem = f"fig10-episode-decisions-{safe_name(checkpoint.model_id)}"
    source = f"{checkpoint.path}, episode seed {record.seed}"
    artifacts = [save(
        fig, table, out, stem,
        section="Fig. 10: decisions in one episode", title=title,
        caption=f"Life of each cutter (rows) over strokes {lo}-{hi - 1}, with the cutters "
        "replaced (x), moved (circle at the old position, line to the new one) and asked to move "
        "outwards (square: invalid, nothing changes, but the reward counts it as a move); the "
        "reward per stroke above.",
        source=source,
    )]
    life_title = (f"{checkpoint.model_id} ({checkpoint.algorithm}), episode seed {record.seed}, "
                  f"strokes {lo}-{hi - 1}: reward {record.rewards[lo:hi].sum():.1f}")
    plot_episode(record, out / f"fig11-episode-{safe_name(checkpoint.model_id)}.png",
                 title=life_title, strokes=(lo, hi))
    artifacts.append(Artifact(
        "Fig. 11: cutter life, moves and replacements in one episode",
        f"fig11-episode-{safe_name(checkpoint.model_id)}.png", f"{stem}.csv", life_title,
        "Cutter life per position, moved and replaced cutters per stroke (with how often each "
        "position was acted on) and the reward per stroke (tbmsim.plotting.plot_episode).",
        source,
    ))
    return artifacts
