"""Tune the bundling rules on training seeds, then score them and the repo's rules on held-out
seeds with a paired comparison against the threshold rule.

    python -m research.experiments.tune_rules --trials 60 --out research/results/rules.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import optuna

from research.rules import HorizonRule, UrgencyRule
from tbmsim.config import SiteConfig
from tbmsim.evaluation import (
    TEST_SEED_BASE,
    TRAIN_SEED_BASE,
    evaluate,
    paired_difference,
)
from tbmsim.policies import ThresholdRule, WearForecastRule


def _summary(result) -> dict:
    return {
        "policy": result.policy,
        "mean": result.reward.mean,
        "std": result.reward.std,
        "entries": result.entries_stat.mean,
        "replaced_per_stroke": result.replaced.mean,
        "moved_per_stroke": result.moved.mean,
        "broken_per_stroke": result.broken.mean,
        "bearing_failures": result.bearing_failures_stat.mean,
    }


def tune(
    config: SiteConfig, trials: int, episodes: int, seed: int, min_horizon: float = 30.0
) -> dict:
    wear = HorizonRule.for_site(config).wear

    def objective(trial: optuna.Trial) -> float:
        rule = UrgencyRule(
            wear=wear,
            horizon=trial.suggest_float("horizon", min_horizon, 120.0),
            urgency=trial.suggest_float("urgency", min_horizon / 15, 60.0),
            span_bonus=trial.suggest_float("span_bonus", 0.0, 60.0),
        )
        return evaluate(rule, config, episodes=episodes, seed=TRAIN_SEED_BASE).reward.mean

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed))
    # The hand-picked setting from the first grid is a sensible start for the sampler.
    study.enqueue_trial({"horizon": 60.0, "urgency": 20.0, "span_bonus": 0.0})
    study.optimize(objective, n_trials=trials)
    return {"params": study.best_params, "train_mean": study.best_value}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=60)
    parser.add_argument("--train-episodes", type=int, default=100)
    parser.add_argument("--test-episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cutter-life", type=float, default=None)
    parser.add_argument("--bearing-check-mode", choices=["paper", "code"], default=None)
    parser.add_argument(
        "--min-horizon",
        type=float,
        default=30.0,
        help="lower end of the horizon search, in strokes (lower it for short cutter lives)",
    )
    parser.add_argument("--out", type=Path, default=Path("research/results/rules.json"))
    args = parser.parse_args(argv)
    overrides = {}
    if args.cutter_life is not None:
        overrides["cutter_life"] = args.cutter_life
    if args.bearing_check_mode is not None:
        overrides["bearing_check_mode"] = args.bearing_check_mode
    config = SiteConfig().with_overrides(**overrides) if overrides else SiteConfig()
    started = time.monotonic()
    best = tune(config, args.trials, args.train_episodes, args.seed, args.min_horizon)
    tuned = UrgencyRule.for_site(config, **best["params"])
    rules = [ThresholdRule(), WearForecastRule(), tuned]
    results = [evaluate(r, config, episodes=args.test_episodes, seed=TEST_SEED_BASE) for r in rules]
    report = {
        "site_overrides": overrides,
        "tuning": best,
        "test_seed_base": TEST_SEED_BASE,
        "test": [_summary(r) for r in results],
        "paired_vs_threshold": {r.policy: paired_difference(r, results[0]) for r in results[1:]},
        "wall_s": time.monotonic() - started,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
