"""The best rule with its entries' spans narrowed by inward moves, on validation seeds.

    python -m research.experiments.narrowed_rule --episodes 80 \
        --out research/results/narrowed_rule.json

Each entry plan of the best rule (``tbmsim.policies.best_rule``) goes through
``tbmsim.narrowing.narrow_span`` at each ``--life-prices`` value. Each is then played on the
same validation seeds as the rule itself and paired with it per seed. No rollout is involved:
this measures what the narrowing alone is worth, before it went into the planner.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from research.experiments.reports import command_line, save_report
from tbmsim.actions import Plan
from tbmsim.config import SiteConfig
from tbmsim.evaluation import VALIDATION_SEED_BASE, evaluate, paired_interval
from tbmsim.narrowing import narrow_span
from tbmsim.policies import best_rule


class NarrowedRule:
    """A rule whose entry plans are narrowed by :func:`tbmsim.narrowing.narrow_span`."""

    def __init__(self, rule, config: SiteConfig, life_price: float) -> None:
        self.rule, self.config, self.life_price = rule, config, life_price
        self.name = f"{rule.name} narrowed (life price {life_price:g})"

    def __call__(self, life: np.ndarray) -> Plan:
        plan = self.rule(life)
        return narrow_span(np.asarray(life, dtype=np.float64), plan, self.config, self.life_price)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=80)
    parser.add_argument("--seed", type=int, default=VALIDATION_SEED_BASE)
    parser.add_argument("--life-prices", default="0,1,2,4")
    parser.add_argument("--out", type=Path, default=Path("research/results/narrowed_rule.json"))
    args = parser.parse_args(argv)
    config = SiteConfig()
    rule = best_rule(config=config)
    plain = evaluate(rule, config, args.episodes, args.seed)
    rows = []
    for price in (float(p) for p in args.life_prices.split(",")):
        narrowed = evaluate(NarrowedRule(rule, config, price), config, args.episodes, args.seed)
        difference = np.array(narrowed.episode_reward) - np.array(plain.episode_reward)
        rows.append({
            "life_price": price,
            "mean_reward": narrowed.reward.mean,
            "minus_rule": paired_interval(difference),
            "moved_per_episode": narrowed.moved.mean * config.strokes_per_episode,
            "replaced_per_episode": narrowed.replaced.mean * config.strokes_per_episode,
            "entries_per_episode": narrowed.entries_stat.mean,
        })
        print(rows[-1], flush=True)
    report = {
        "command": command_line("research.experiments.narrowed_rule", argv),
        "rule": rule.name,
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "rule_mean_reward": plain.reward.mean,
        "rule_replaced_per_episode": plain.replaced.mean * config.strokes_per_episode,
        "rule_entries_per_episode": plain.entries_stat.mean,
        "by_life_price": rows,
    }
    save_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
