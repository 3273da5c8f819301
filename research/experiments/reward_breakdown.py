"""Where a policy's lost reward goes, per episode: entry (delta), span (gamma), replacement
(alpha) and movement (beta) penalties, broken-cutter strokes, bearing failures, and how many
entries a blocky event forced.

    python -m research.experiments.reward_breakdown --episodes 50 \
        --out research/results/reward_breakdown.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from research.train import load_rule
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TRAIN_SEED_BASE, run_episode
from tbmsim.policies import ThresholdRule, WearForecastRule


def breakdown(policy, config: SiteConfig, episodes: int) -> dict:
    env = CutterChangingEnv(config=config)
    n = config.n_cutters
    w = config.cutter_weights
    c_w = float(w.sum())
    keys = (
        "reward",
        "entries",
        "entries_after_blocky",
        "delta",
        "span",
        "replacement",
        "movement",
        "broken_cutter_strokes",
        "bearing_failure_strokes",
    )
    total = dict.fromkeys(keys, 0.0)
    for seed in range(TRAIN_SEED_BASE, TRAIN_SEED_BASE + episodes):
        record = run_episode(policy, env, seed, keep_infos=True)
        total["reward"] += record.total_reward
        for stroke, info in enumerate(record.infos):
            acted = [*info["replaced"], *info["moved"]]
            total["broken_cutter_strokes"] += (n - info["good_cutters"]) / n
            total["bearing_failure_strokes"] += info["bearing_failure"]
            if not acted:
                continue
            total["entries"] += 1
            total["delta"] += config.delta
            total["span"] += config.gamma * (max(acted) - min(acted) + 1) / n
            total["replacement"] += config.alpha * float(w[info["replaced"]].sum()) / c_w
            total["movement"] += config.beta * float(w[info["moved"]].sum()) / c_w
            if stroke > 0 and record.infos[stroke - 1]["blocky_broken"]:
                total["entries_after_blocky"] += 1
    return {
        "policy": getattr(policy, "name", str(policy)),
        **{k: v / episodes for k, v in total.items()},
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--rule-settings", type=Path, default=Path("research/results/rules.json"))
    parser.add_argument("--out", type=Path, default=Path("research/results/reward_breakdown.json"))
    args = parser.parse_args(argv)
    config = SiteConfig()
    policies = [ThresholdRule(), WearForecastRule(), load_rule(config, args.rule_settings)]
    report = {
        "training_seeds": [TRAIN_SEED_BASE, args.episodes],
        "per_episode": [breakdown(p, config, args.episodes) for p in policies],
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
