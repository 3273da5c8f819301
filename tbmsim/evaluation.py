"""Evaluate a policy on seeded episodes: total reward and the paper's Table 3 columns."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict

from tbmsim.actions import Plan
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv

__all__ = [
    "EpisodeRecord",
    "EvaluationResult",
    "Stat",
    "evaluate",
    "per_km_figures",
    "run_episode",
    "TRAIN_SEED_BASE",
    "VALIDATION_SEED_BASE",
    "TEST_SEED_BASE",
    "seeds",
]

# Disjoint seed ranges: tuning and training draw from the first, model selection from the
# second, and every number we report comes from the third (held out).
TRAIN_SEED_BASE = 0
VALIDATION_SEED_BASE = 1_000_000
TEST_SEED_BASE = 2_000_000


def seeds(base: int, episodes: int) -> list[int]:
    return list(range(base, base + episodes))


class Stat(BaseModel):
    model_config = ConfigDict(frozen=True)
    mean: float
    std: float
    min: float
    max: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Stat:
        v = np.asarray(values, dtype=np.float64)
        return cls(mean=float(v.mean()), std=float(v.std()), min=float(v.min()), max=float(v.max()))


class EvaluationResult(BaseModel):
    """Per-episode figures and their mean/std/min/max (per stroke where the name says so)."""

    model_config = ConfigDict(frozen=True)
    policy: str
    seeds: list[int]
    episode_reward: list[float]
    replaced_per_stroke: list[float]
    moved_per_stroke: list[float]
    broken_per_stroke: list[float]
    entries: list[int]
    bearing_failures: list[int]
    reward: Stat
    replaced: Stat
    moved: Stat
    broken: Stat
    entries_stat: Stat
    bearing_failures_stat: Stat

    @property
    def strokes_between_entries(self) -> float:
        total_entries = sum(self.entries)
        return (
            float("inf") if total_entries == 0 else self.n_strokes * len(self.seeds) / total_entries
        )

    n_strokes: int = 0

    def per_km(self, config: SiteConfig) -> dict[str, float | None]:
        """:func:`per_km_figures` of these episodes."""
        return per_km_figures(
            self.entries_stat.mean, self.replaced.mean + self.moved.mean, self.n_strokes, config
        )

    def table_row(self) -> dict[str, float | str]:
        return {
            "policy": self.policy,
            "mean reward": self.reward.mean,
            "std": self.reward.std,
            "min": self.reward.min,
            "replaced / stroke": self.replaced.mean,
            "moved / stroke": self.moved.mean,
            "broken / stroke": self.broken.mean,
            "entries / episode": self.entries_stat.mean,
            "bearing failures / episode": self.bearing_failures_stat.mean,
        }


def per_km_figures(
    entries_per_episode: float, changed_per_stroke: float, strokes: int, config: SiteConfig
) -> dict[str, float | None]:
    """A site engineer's figures per km of advance: cutterhead entries, cutters changed
    (replaced, or moved with a new cutter put in), and, where the site gives them, downtime
    hours (``entry_minutes``, ``cutter_change_minutes``) and cutter cost (``cutter_price``).
    Advance: ``strokes`` * ``stroke_length`` per episode."""
    km = strokes * config.stroke_length / 1000.0
    entries = entries_per_episode / km
    changed = changed_per_stroke * strokes / km
    downtime = None
    if config.entry_minutes is not None and config.cutter_change_minutes is not None:
        downtime = (entries * config.entry_minutes + changed * config.cutter_change_minutes) / 60
    cost = None if config.cutter_price is None else changed * config.cutter_price
    return {
        "entries_per_km": entries,
        "cutters_changed_per_km": changed,
        "downtime_hours_per_km": downtime,
        "cutter_cost_per_km": cost,
    }


@dataclass
class EpisodeRecord:
    """Everything one episode did, stroke by stroke (for plots and the paired comparison)."""

    seed: int
    life: np.ndarray  # (n_s + 1, n): observed life before each stroke's action, then the last
    rewards: np.ndarray
    replaced: list[list[int]] = field(default_factory=list)
    moves: list[list[tuple[int, int]]] = field(default_factory=list)
    moved: list[list[int]] = field(default_factory=list)
    broken_after_action: np.ndarray | None = None
    bearing_failures: int = 0
    infos: list[dict] = field(default_factory=list)

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())

    @property
    def entries(self) -> int:
        return sum(1 for r, m in zip(self.replaced, self.moved, strict=True) if r or m)


PolicyLike = Callable[[np.ndarray], "Plan | np.ndarray"]


def run_episode(
    policy: PolicyLike, env: CutterChangingEnv, seed: int, keep_infos: bool = False
) -> EpisodeRecord:
    """Run one seeded episode; the policy returns a :class:`Plan` or a raw action vector."""
    if hasattr(policy, "reset"):
        policy.reset()
    obs, _ = env.reset(seed=seed)
    n_s = env.config.strokes_per_episode
    life = np.empty((n_s + 1, env.n_cutters), dtype=np.float32)
    rewards = np.empty(n_s, dtype=np.float64)
    broken = np.empty(n_s, dtype=np.int64)
    record = EpisodeRecord(seed=seed, life=life, rewards=rewards)
    failures = 0
    for s in range(n_s):
        life[s] = obs
        decision = policy(obs)
        if isinstance(decision, Plan):
            obs, r, terminated, truncated, info = env.step_plan(decision)
        else:
            obs, r, terminated, truncated, info = env.step(np.asarray(decision))
        rewards[s] = r
        broken[s] = env.n_cutters - info["good_cutters"]
        failures += info["bearing_failure"]
        record.replaced.append(info["replaced"])
        record.moved.append(info["moved"])
        record.moves.append(info["moves"])
        if keep_infos:
            record.infos.append(info)
        if terminated or truncated:
            break
    life[n_s] = obs
    record.broken_after_action = broken
    record.bearing_failures = failures
    return record


def evaluate(
    policy: PolicyLike,
    config: SiteConfig | None = None,
    episodes: int = 100,
    seed: int = TEST_SEED_BASE,
    *,
    name: str | None = None,
    geology_log: str | None = None,
) -> EvaluationResult:
    """Run ``episodes`` episodes with seeds ``seed, seed+1, ...`` and summarise them."""
    if episodes < 1:
        raise ValueError("episodes must be at least 1")
    config = config or SiteConfig()
    env = CutterChangingEnv(config=config, geology_log=geology_log)
    n_s = config.strokes_per_episode
    per: dict[str, list] = {
        k: [] for k in ("reward", "replaced", "moved", "broken", "entries", "bf")
    }
    episode_seeds = seeds(seed, episodes)
    for s in episode_seeds:
        rec = run_episode(policy, env, s)
        per["reward"].append(rec.total_reward)
        per["replaced"].append(sum(map(len, rec.replaced)) / n_s)
        per["moved"].append(sum(map(len, rec.moved)) / n_s)
        per["broken"].append(float(rec.broken_after_action.mean()))
        per["entries"].append(rec.entries)
        per["bf"].append(rec.bearing_failures)
    return EvaluationResult(
        policy=name or getattr(policy, "name", type(policy).__name__),
        seeds=episode_seeds,
        episode_reward=per["reward"],
        replaced_per_stroke=per["replaced"],
        moved_per_stroke=per["moved"],
        broken_per_stroke=per["broken"],
        entries=per["entries"],
        bearing_failures=per["bf"],
        reward=Stat.of(per["reward"]),
        replaced=Stat.of(per["replaced"]),
        moved=Stat.of(per["moved"]),
        broken=Stat.of(per["broken"]),
        entries_stat=Stat.of(per["entries"]),
        bearing_failures_stat=Stat.of(per["bf"]),
        n_strokes=n_s,
    )


def paired_difference(a: EvaluationResult, b: EvaluationResult) -> dict[str, float]:
    """Per-seed reward differences a - b on the same seeds: mean and a 95% t interval."""
    if a.seeds != b.seeds:
        raise ValueError("a paired comparison needs the same seeds on both sides")
    return paired_interval(np.asarray(a.episode_reward) - np.asarray(b.episode_reward))


def paired_interval(differences: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Mean of per-seed differences and its 95% t interval (NaN bounds below 2 seeds)."""
    d = np.asarray(differences, dtype=np.float64)
    n = len(d)
    mean = float(d.mean())
    if n < 2:
        return {"mean": mean, "low": float("nan"), "high": float("nan"), "n": n}
    from scipy import stats

    half = float(stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / np.sqrt(n))
    return {"mean": mean, "low": mean - half, "high": mean + half, "n": n}
