"""The perfect-foresight planner given the planner's span narrowing: a ceiling with moves.

    python -m research.experiments.oracle_narrow_check --episodes 60 --workers 2 \
        --out research/results/oracle_narrow_check.json

The oracle (``tbmsim.oracle``) searches replacement-only plans. A causal planner that narrows
its entries' spans by inward moves (``tbmsim.narrowing.narrow_span``) can do what the oracle
could not, so its share of the oracle's gap would overstate what it closes. This gives the
oracle the same moves: at each entry of its plan, in stroke order, the plan narrowed by
``narrow_span`` (life priced at ``--life-price``, the planner's terminal price) is tried and
kept where the replayed episode's reward rises. The result is a lower estimate of the ceiling
with moves; its gap over the rule is the yardstick for a planner that narrows
(``bench/planner.py gap --oracle-narrowed``).

Each seed's oracle plan is searched again (``tbmsim.oracle.plan_episode``, no bound: the bound
does not change the plan); its reward is checked equal to the one in ``--oracle`` where that
file has the seed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

from research.experiments.oracle_moves_check import lives_before_each_action
from research.experiments.reports import command_line, save_report
from tbmsim.actions import Plan
from tbmsim.config import SiteConfig
from tbmsim.evaluation import TEST_SEED_BASE
from tbmsim.narrowing import narrow_span
from tbmsim.oracle import OracleSettings, plan_episode, replay


def narrow_plans(
    config: SiteConfig, seed: int, plans: list[Plan], reward: float, life_price: float
) -> tuple[list[Plan], float, int, int]:
    """Each entry's plan narrowed where that raises the episode's replayed reward, in stroke
    order; returns the plans, their reward, entries tried and entries kept."""
    plans = list(plans)
    lives = lives_before_each_action(config, seed, plans)
    tried = kept = 0
    for s, plan in enumerate(plans):
        narrowed = narrow_span(lives[s], plan, config, life_price)
        if narrowed == plan:
            continue
        tried += 1
        trial = [*plans[:s], narrowed, *plans[s + 1 :]]
        value = replay(config, seed, trial)
        if value > reward + 1e-9:
            plans, reward = trial, value
            kept += 1
            # Later strokes see the lives the kept moves leave.
            lives = lives_before_each_action(config, seed, plans)
    return plans, reward, tried, kept


def _check_seed(task: tuple[int, float]) -> dict:
    seed, life_price = task
    config = SiteConfig()
    started = time.perf_counter()
    result = plan_episode(seed, config, OracleSettings(bound_iterations=0))
    searched = time.perf_counter() - started
    plans, reward, tried, kept = narrow_plans(
        config, seed, result.plans, result.reward, life_price
    )
    moves = sum(len(p.moves) for p in plans)
    return {"seed": seed, "oracle": result.reward, "narrowed": reward,
            "gain": reward - result.reward, "entries_tried": tried, "entries_kept": kept,
            "moves": moves, "search_seconds": searched,
            "narrow_seconds": time.perf_counter() - started - searched}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--life-price", type=float, default=2.0)
    parser.add_argument("--oracle", type=Path, default=Path("research/results/oracle_gap.json"),
                        help="the oracle's rewards to check the searched plans against")
    parser.add_argument("--out", type=Path,
                        default=Path("research/results/oracle_narrow_check.json"))
    args = parser.parse_args(argv)
    known = {}
    if args.oracle.exists():
        known = {r["seed"]: r["reward"]
                 for r in json.loads(args.oracle.read_text(encoding="utf-8"))["per_seed"]}
    tasks = [(seed, args.life_price) for seed in range(args.seed, args.seed + args.episodes)]
    rows = []
    if args.workers <= 1:
        results = map(_check_seed, tasks)
        pool = None
    else:
        pool = multiprocessing.get_context("spawn").Pool(args.workers)
        results = pool.imap(_check_seed, tasks)
    try:
        for row in results:
            if row["seed"] in known and abs(known[row["seed"]] - row["oracle"]) > 1e-6:
                raise SystemExit(
                    f"seed {row['seed']}: the oracle's plan scores {row['oracle']}, "
                    f"{args.oracle} says {known[row['seed']]}"
                )
            rows.append(row)
            print(json.dumps(rows[-1]), flush=True)
    finally:
        if pool is not None:
            pool.close()
    report = {
        "command": command_line("research.experiments.oracle_narrow_check", argv),
        "life_price": args.life_price,
        "seeds": [tasks[0][0], tasks[-1][0]],
        "mean_gain": float(np.mean([r["gain"] for r in rows])),
        "max_gain": float(np.max([r["gain"] for r in rows])),
        "moves_per_episode": float(np.mean([r["moves"] for r in rows])),
        "per_seed": rows,
    }
    save_report(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
