"""Grid search of the rule-based policies' parameters on training seeds."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from tbmsim.config import SiteConfig
from tbmsim.evaluation import TRAIN_SEED_BASE, evaluate
from tbmsim.policies import RULE_KINDS, make_rule

__all__ = ["RULE_GRIDS", "tune_rules", "write_rule_settings"]

_Y = [round(float(v), 2) for v in np.arange(0.30, 0.751, 0.05)]

# Ranges around today's practice; "x=None" rules tolerate broken cutters until fewer than k
# are good, which the bearing-failure check usually punishes.
RULE_GRIDS: dict[str, dict[str, list[Any]]] = {
    "never_act": {},
    "replace_broken": {},
    "threshold": {"x": [None, 0.0, 0.02, 0.05], "k": [0, 39, 40], "y": _Y},
    "threshold_move": {"x": [0.0], "k": [0], "y": _Y, "move_min": [0.2, 0.3, 0.4, 0.5]},
    "wear_forecast": {"x": [0.0], "horizon": [20, 30, 40, 60, 80, 120], "y": [0.0, 0.3, 0.5]},
    # Around the optimum an Optuna search found in research/ (docs/agent.md).
    "urgency": {
        "horizon": [40.0, 45.0, 50.0, 55.0, 60.0],
        "urgency": [4.0, 6.0, 8.0, 10.0],
        "span_bonus": [0.0, 15.0, 25.0, 35.0],
    },
}


def _grid(kind: str) -> Iterator[dict[str, Any]]:
    grid = RULE_GRIDS[kind]
    keys = list(grid)
    for values in itertools.product(*(grid[k] for k in keys)):
        params = dict(zip(keys, values, strict=True))
        # A threshold rule that never enters is "never act", already its own row.
        if params.get("x", 0.0) is None and params.get("k", 1) == 0:
            continue
        yield params


def tune_rules(
    config: SiteConfig,
    episodes: int = 30,
    seed: int = TRAIN_SEED_BASE,
    kinds: list[str] | None = None,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:
    """Best parameters per rule kind by mean episode reward on the given training seeds."""
    best: dict[str, dict[str, Any]] = {}
    for kind in kinds or list(RULE_KINDS):
        for params in _grid(kind):
            result = evaluate(make_rule(kind, config, **params), config, episodes, seed)
            if kind not in best or result.reward.mean > best[kind]["train_mean_reward"]:
                best[kind] = {
                    "params": params,
                    "train_mean_reward": round(result.reward.mean, 4),
                }
            if progress:
                print(f"{kind} {params}: {result.reward.mean:.2f}", flush=True)
    return best


def write_rule_settings(
    best: dict[str, dict[str, Any]],
    path: str | Path,
    *,
    config: SiteConfig,
    episodes: int,
    seed: int,
    command: str,
) -> Path:
    path = Path(path)
    winner = max(best, key=lambda k: best[k]["train_mean_reward"])
    document = {
        "command": command,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "training_seeds": {"first": seed, "episodes": episodes},
        "site_config_is_default": config == SiteConfig(),
        "best": winner,
        "rules": best,
    }
    path.write_text(
        "# Written by the command below; rerun it to regenerate. Do not edit by hand.\n"
        + yaml.safe_dump(document, sort_keys=False),
        encoding="utf-8",
    )
    return path
