"""Would a simpler rollout continuation than the urgency rule do better? Each candidate
continuation played alone, as a whole policy, on validation seeds (issue 19).

    python -m research.experiments.continuation_policies --episodes 40 \
        --out research/results/continuation_policies.json

A rollout planner scores a candidate plan by "candidate now, then a base policy"; a base policy
that is worse than the rule as a policy is no better a continuation. Played here, paired per
seed with the best rule of the shipped model's site (``urgency(horizon=50, urgency=4,
span_bonus=25)``): that rule with each entry's wear per stroke read from the last stroke
(``tbmsim.rollout.last_rotations``; ``blend`` 0.5: the geometric mean of that and the site's
mean wear), the rule with every cutter inside its entry's span failing within ``fill``
strokes at mean wear added, and the model's candidate critic (``CriticRule``, the
continuation ``tbmsim.rollout.critic_continuation`` runs).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from research.experiments.reports import command_line
from tbmsim.actions import Plan
from tbmsim.checkpoint import load_checkpoint
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import VALIDATION_SEED_BASE, paired_interval, run_episode
from tbmsim.rollout import last_rotations

ROOT = Path(__file__).resolve().parents[2]


class RuleVariant:
    """The urgency rule with its wear read from the last stroke and/or its span filled."""

    def __init__(self, rule, config, *, ground: bool = False, blend: float = 1.0,
                 fill: float | None = None) -> None:
        self.rule, self.config = rule, config
        self.ground, self.blend, self.fill = ground, blend, fill
        self.wear = np.asarray(rule.wear, dtype=np.float64)
        self.per_rotation = config.rolling_distances / config.cutter_life
        self.previous: np.ndarray | None = None

    def reset(self) -> None:
        self.previous = None

    def __call__(self, observation: np.ndarray) -> Plan:
        life = np.asarray(observation, dtype=np.float64)
        previous, self.previous = self.previous, life.copy()
        if life.min() > 0:
            return Plan()
        wear = self.wear
        if self.ground:
            rotations = last_rotations(self.config, previous, life)
            if rotations is not None:
                wear = (rotations * self.per_rotation) ** self.blend * wear ** (1 - self.blend)
        r = self.rule
        broken = life <= 0
        worn = ~broken & (life < np.minimum(wear * r.horizon, 1.0))
        if worn.any():
            soonest = float((life[worn] / wear[worn]).min())
            both, alone = np.flatnonzero(broken | worn), np.flatnonzero(broken)
            extra = (both.max() - both.min()) - (alone.max() - alone.min())
            if soonest >= r.urgency + r.span_bonus * (1 - extra / len(life)):
                worn[:] = False
        mask = broken | worn
        if self.fill is not None:
            acted = np.flatnonzero(mask)
            inside = np.zeros_like(mask)
            inside[acted[0] : acted[-1] + 1] = True
            mask |= inside & (life / self.wear < self.fill)
        return Plan.from_sorted(tuple(np.flatnonzero(mask).tolist()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--model", default="critic-plan-0")
    parser.add_argument(
        "--out", type=Path, default=ROOT / "research/results/continuation_policies.json"
    )
    args = parser.parse_args(argv)
    checkpoint = load_checkpoint(ROOT / "models" / args.model)
    # The rule the service compares the model with (its manifest's tuned site rules).
    rule = checkpoint.baseline_rule
    if rule is None or checkpoint.feature_critic is None:
        raise SystemExit(f"{args.model}: needs tuned site rules and a candidate critic")
    config = checkpoint.site_config
    variants = {
        "rule, wear read from the last stroke": RuleVariant(rule, config, ground=True),
        "rule, wear geometric mean of last stroke and site": RuleVariant(
            rule, config, ground=True, blend=0.5),
        "rule, span filled with cutters failing within 50": RuleVariant(rule, config, fill=50),
        "rule, span filled with cutters failing within 100": RuleVariant(rule, config, fill=100),
        "rule, span filled with cutters failing within 200": RuleVariant(rule, config, fill=200),
        "rule, wear read from the last stroke, span filled within 100": RuleVariant(
            rule, config, ground=True, fill=100),
        "the model's candidate critic (CriticRule)": checkpoint.feature_critic,
    }
    env = CutterChangingEnv(config=config)
    seeds = list(range(VALIDATION_SEED_BASE, VALIDATION_SEED_BASE + args.episodes))
    base = np.array([run_episode(rule, env, s).total_reward for s in seeds])
    rows = []
    for name, policy in variants.items():
        reward = np.array([run_episode(policy, env, s).total_reward for s in seeds])
        diff = paired_interval(reward - base)
        rows.append({"policy": name, "mean_reward": float(reward.mean()), "minus_rule": diff})
        print(f"{name}: {reward.mean():.3f}, - rule {diff['mean']:+.3f} "
              f"[{diff['low']:+.3f}, {diff['high']:+.3f}]", flush=True)
    report = {
        "command": command_line("research.experiments.continuation_policies", argv),
        "rule": rule.name,
        "rule_mean_reward": float(base.mean()),
        "seeds": [seeds[0], seeds[-1]],
        "policies": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
