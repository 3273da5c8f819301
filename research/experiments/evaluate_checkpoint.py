"""A research.train checkpoint on held-out seeds of a changed site (e.g. the published code's
bearing check), paired against the repo's rules on the same seeds.

    python -m research.experiments.evaluate_checkpoint runs/reproduce/seed-0/checkpoint \
        --bearing-check-mode code --out research/results/agent_code_bearing.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from research.train import summarise
from tbmsim.checkpoint import load_checkpoint
from tbmsim.evaluation import TEST_SEED_BASE, evaluate, paired_difference
from tbmsim.policies import ThresholdRule, best_rule


class _CheckpointPolicy:
    def __init__(self, checkpoint) -> None:
        self.checkpoint = checkpoint
        self.name = checkpoint.model_id

    def reset(self) -> None:
        pass

    def __call__(self, observation):
        # Through the checkpoint's own observation (its features), as the service asks it.
        return self.checkpoint.predict(self.checkpoint.observe(observation))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--bearing-check-mode", choices=["paper", "code"], default=None)
    parser.add_argument("--cutter-life", type=float, default=None)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    checkpoint = load_checkpoint(args.checkpoint)
    overrides = {
        k: v
        for k, v in (
            ("bearing_check_mode", args.bearing_check_mode),
            ("cutter_life", args.cutter_life),
        )
        if v is not None
    }
    config = checkpoint.site_config.with_overrides(**overrides)
    agent = evaluate(_CheckpointPolicy(checkpoint), config, args.episodes, TEST_SEED_BASE)
    rules = [ThresholdRule(), best_rule()]
    results = [evaluate(r, config, args.episodes, TEST_SEED_BASE) for r in rules]
    report = {
        "checkpoint": str(args.checkpoint),
        "site_overrides": overrides,
        "agent": summarise(agent),
        "rules": [summarise(r) for r in results],
        "paired_agent_minus": {r.policy: paired_difference(agent, r) for r in results},
    }
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
