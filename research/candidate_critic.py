"""A critic over the rollout policy's candidate plans: regress each candidate's rollout advantage
over the rule's own plan from the state, then act on the regression instead of on one state's
noisy rollouts.

    python -m research.candidate_critic --episodes 60 --futures 64 --out runs/critic-0

Why: the rollout policy (``research.improve.RolloutPolicy``) beats the rule by about 0.16 per
episode on validation seeds, but its per-state winners are noisy (128 sampled futures decide),
and an actor distilled from them lands below the rule (docs/agent.md, section 7). A regression
of the advantages across many states averages that noise; the policy here enters as the rule
does and, at each entry, takes the candidate with the highest predicted advantage when it
exceeds ``--margin``, else the rule's plan. Labels: rule-driven episodes on training seeds, every
entry stroke's candidates scored on ``--futures`` sampled futures (the rollout policy's own
scoring); validation on the validation seeds, paired against the rule.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from research.improve import RolloutPolicy
from research.train import add_setting_arguments, load_rule, site_from_args
from tbmsim.candidates import CandidateCritic, CriticRule
from tbmsim.candidates import family_names as candidate_families
from tbmsim.checkpoint import build_observation, site_mean_wear
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import (
    TEST_SEED_BASE,
    TRAIN_SEED_BASE,
    VALIDATION_SEED_BASE,
    evaluate,
    paired_difference,
)
from tbmsim.policies import UrgencyRule, best_rule

# The candidate families of tbmsim.candidates.candidate_plans with the settings used here.
HORIZONS = (25, 50, 100, 200)
SPAN_HORIZONS = (100, 300)
LIFE_LEVELS = (0.5,)
FEATURES = ("cutter_life", "rule_plan", "strokes_left")
CRITIC_SEED_BASE = TRAIN_SEED_BASE + 7_000_000


def family_names() -> list[str]:
    return candidate_families(HORIZONS, SPAN_HORIZONS, LIFE_LEVELS)


def _state_features(life: np.ndarray, rule, wear: np.ndarray) -> np.ndarray:
    return build_observation(FEATURES, life, wear=wear, rule=rule)


def site_and_rule(
    overrides: dict | None = None, rule_params: dict | None = None
) -> tuple[SiteConfig, UrgencyRule]:
    """The site of ``overrides`` (SiteConfig fields) and its base rule: the urgency rule with
    ``rule_params`` for that site, or the repo's best rule for it when None."""
    config = SiteConfig().with_overrides(**overrides) if overrides else SiteConfig()
    if rule_params is not None:
        return config, UrgencyRule.for_site(config, **rule_params)
    rule = best_rule(config=config)
    if not isinstance(rule, UrgencyRule):
        raise SystemExit(f"the repo's best rule is {rule.name}; the candidate critic needs urgency")
    return config, rule


def _label_episode(
    args: tuple[int, int, int, dict, dict | None],
) -> list[tuple[np.ndarray, str, float]]:
    """(state features, candidate family, mean advantage over the rule's plan) of every
    non-rule candidate at every entry stroke of one rule-driven episode."""
    seed, futures, horizon, overrides, rule_params = args
    config, rule = site_and_rule(overrides, rule_params)
    wear = site_mean_wear(config)
    scorer = RolloutPolicy(
        rule,
        config,
        futures=futures,
        horizon=horizon,
        seed=seed,
        terminal_price=1.0,
        horizons=HORIZONS,
        span_horizons=SPAN_HORIZONS,
        life_levels=LIFE_LEVELS,
    )
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=seed)
    rows = []
    for _ in range(config.strokes_per_episode):
        state = np.asarray(life, dtype=np.float64)
        if state.min() <= 0.0:
            candidates, returns = scorer.values(state)
            advantage = (returns - returns[0]).mean(axis=1)
            features = _state_features(state, rule, wear)
            for candidate, value in zip(candidates[1:], advantage[1:], strict=True):
                rows.append((features, candidate.name, float(value)))
        life, *_ = env.step_plan(rule(state))
    return rows


def fit_critic(rows, families: list[str], steps: int, seed: int) -> CandidateCritic:
    torch.manual_seed(seed)
    index = {name: k for k, name in enumerate(families)}
    x = torch.as_tensor(np.stack([r[0] for r in rows]), dtype=torch.float32)
    family = torch.as_tensor([index[r[1]] for r in rows])
    y = torch.as_tensor([r[2] for r in rows], dtype=torch.float32)
    critic = CandidateCritic(x.shape[1], len(families))
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = torch.randint(len(y), (256,), generator=generator)
        predicted = critic(x[batch]).gather(1, family[batch, None])[:, 0]
        loss = nn.functional.mse_loss(predicted, y[batch])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return critic


def critic_policy(
    critic: CandidateCritic,
    families: list[str],
    margin: float,
    config: SiteConfig | None = None,
    rule: UrgencyRule | None = None,
) -> CriticRule:
    """``rule`` (default: the best rule of ``config``, default: the default site) with each
    entry's plan chosen by ``critic``."""
    config = config or SiteConfig()
    rule = rule or best_rule(config=config)
    wear = site_mean_wear(config)
    return CriticRule(
        rule,
        critic,
        families,
        margin=margin,
        wear=wear,
        input_features=FEATURES,
        critic_inputs=lambda life, rule_plan: _state_features(life, lambda _: rule_plan, wear),
        horizons=HORIZONS,
        span_horizons=SPAN_HORIZONS,
        life_levels=LIFE_LEVELS,
    )


def _load_run(folder: Path) -> tuple[CandidateCritic, list[str], SiteConfig, UrgencyRule, dict]:
    """A :func:`main` run's critic (weights only, ``torch.load(weights_only=True)``), its
    families, site, base rule and site overrides (runs before settings were recorded: the
    default site)."""
    summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    families = list(summary["families"])
    overrides = summary.get("site_overrides") or {}
    config, rule = site_and_rule(overrides, summary.get("rule_params"))
    critic = CandidateCritic(len(FEATURES) * config.n_cutters, len(families))
    critic.load_state_dict(torch.load(folder / "critic.pt", weights_only=True))
    critic.eval()
    return critic, families, config, rule, overrides


def load_critic(folder: Path) -> tuple[CandidateCritic, list[str]]:
    """A critic saved by :func:`main` and its candidate families."""
    critic, families, *_ = _load_run(folder)
    return critic, families


def load_critic_rule(folder: Path, margin: float) -> tuple[CriticRule, dict]:
    """The rule-with-critic of a :func:`main` run, on the site and over the rule it was fitted
    for, and that site's overrides."""
    critic, families, config, rule, overrides = _load_run(folder)
    return critic_policy(critic, families, margin, config, rule), overrides


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=60, help="rule-driven labelling episodes")
    p.add_argument("--futures", type=int, default=64)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--steps", type=int, default=4000, help="critic gradient steps")
    p.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.01, 0.02])
    p.add_argument("--val-episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--test-margin",
        type=float,
        default=None,
        help="with --test-episodes: the margin (chosen on validation) to test on held-out seeds",
    )
    p.add_argument("--test-episodes", type=int, default=0)
    add_setting_arguments(p)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    start = time.monotonic()
    config, overrides = site_from_args(args)
    rule_params = (
        {k: v for k, v in load_rule(config, args.rule_settings).model_dump().items() if k != "wear"}
        if args.rule_settings
        else None
    )
    config, base = site_and_rule(overrides, rule_params)
    first = CRITIC_SEED_BASE + args.seed * 10_000
    jobs = [
        (s, args.futures, args.horizon, overrides, rule_params)
        for s in range(first, first + args.episodes)
    ]
    with multiprocessing.get_context("fork").Pool(args.workers) as pool:
        rows = [row for episode in pool.map(_label_episode, jobs) for row in episode]
    labelled = time.monotonic() - start
    families = family_names()
    critic = fit_critic(rows, families, args.steps, args.seed)
    rule = evaluate(base, config, args.val_episodes, VALIDATION_SEED_BASE)
    results = {}
    for margin in args.margins:
        policy = critic_policy(critic, families, margin, config, base)
        result = evaluate(policy, config, args.val_episodes, VALIDATION_SEED_BASE)
        results[f"{margin:g}"] = {
            "mean": float(result.reward.mean),
            "minus_rule": paired_difference(result, rule),
            "overruled_per_episode": policy.overruled / args.val_episodes,
        }
        print(json.dumps({"margin": margin, **results[f"{margin:g}"]}), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    torch.save(critic.state_dict(), args.out / "critic.pt")
    test = None
    if args.test_episodes and args.test_margin is not None:
        policy = critic_policy(critic, families, args.test_margin, config, base)
        ours = evaluate(policy, config, args.test_episodes, TEST_SEED_BASE)
        theirs = evaluate(base, config, args.test_episodes, TEST_SEED_BASE)
        test = {
            "margin": args.test_margin,
            "mean": float(ours.reward.mean),
            "rule_mean": float(theirs.reward.mean),
            "minus_rule": paired_difference(ours, theirs),
            "overruled_per_episode": policy.overruled / args.test_episodes,
        }
        print(json.dumps({"test": test}), flush=True)
    summary = {
        "command": ["python", "-m", "research.candidate_critic", *(argv or sys.argv[1:])],
        "site_overrides": overrides,
        "rule": base.name,
        "rule_params": rule_params,
        "labelled_candidates": len(rows),
        "labelling_s": labelled,
        "wall_s": time.monotonic() - start,
        "rule_validation": float(rule.reward.mean),
        "validation_seeds": [VALIDATION_SEED_BASE, args.val_episodes],
        "by_margin": results,
        "families": families,
        "critic": "critic.pt",
        "test": test,
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
