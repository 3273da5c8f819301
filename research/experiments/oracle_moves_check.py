"""Do moves matter to the perfect-foresight planner, which searches replacement-only plans?

    python -m research.experiments.oracle_moves_check --episodes 5 \
        --out research/results/oracle_moves_check.json

At every entry of the planner's plan, try to hand an end of the entry's span to a used cutter
moved in from inside it: "replace j and i" becomes "move i -> j" (i > j gets a new cutter, j
gets i's used one, j leaves the span). Each trial is replayed in the environment over the whole
episode and kept when the episode's reward rises; greedy, until no trial gains.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from research.experiments.reports import command_line, save_report
from tbmsim.actions import Move, Plan
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE
from tbmsim.oracle import OracleSettings, plan_episode, replay


def lives_before_each_action(config: SiteConfig, seed: int, plans: list[Plan]) -> np.ndarray:
    env = CutterChangingEnv(config=config)
    env.reset(seed=seed)
    lives = np.empty((len(plans), env.n_cutters))
    for s, plan in enumerate(plans):
        lives[s] = env.state
        env.step_plan(plan)
    return lives


def improve_with_moves(config: SiteConfig, seed: int, plans: list[Plan], reward: float,
                       sources: int = 3) -> tuple[list[Plan], float, int, int]:
    """Greedy single-move improvements; returns the plans, their reward, trials and moves kept."""
    trials = kept = 0
    improved = True
    while improved:
        improved = False
        lives = lives_before_each_action(config, seed, plans)
        for s, plan in enumerate(plans):
            replaced = list(plan.replace)
            if len(replaced) < 2 or plan.moves:
                continue
            j = replaced[0]
            used = [i for i in replaced[1:] if lives[s][i] > 0][-sources:]
            for i in used:
                trials += 1
                trial = Plan(tuple(k for k in replaced if k not in (i, j)), (Move(i, j),))
                candidate = [*plans[:s], trial, *plans[s + 1 :]]
                value = replay(config, seed, candidate)
                if value > reward + 1e-9:
                    plans, reward, improved = candidate, value, True
                    kept += 1
                    break
            if improved:
                break
    return plans, reward, trials, kept


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    parser.add_argument("--out", type=Path,
                        default=Path("research/results/oracle_moves_check.json"))
    args = parser.parse_args(argv)
    config = SiteConfig()
    rows = []
    for seed in range(args.seed, args.seed + args.episodes):
        result = plan_episode(seed, config, OracleSettings(bound_iterations=0))
        started = time.perf_counter()
        _, reward, trials, kept = improve_with_moves(config, seed, result.plans, result.reward)
        rows.append({"seed": seed, "planner": result.reward, "with_moves": reward,
                     "gain": reward - result.reward, "trials": trials, "moves_kept": kept,
                     "seconds": time.perf_counter() - started})
        print(json.dumps(rows[-1]), flush=True)
    report = {
        "command": command_line("research.experiments.oracle_moves_check", argv),
        "mean_gain": float(np.mean([r["gain"] for r in rows])),
        "max_gain": float(np.max([r["gain"] for r in rows])),
        "per_seed": rows,
    }
    save_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
