"""The rollout (one-step policy iteration) policy: rollouts reproduce the environment, the
candidates, and that the policy overrules the rule only where a candidate is clearly better."""

from __future__ import annotations

import json

import numpy as np
import pytest

from research.improve import (
    OracleRolloutPolicy,
    RolloutPolicy,
    candidate_plans,
    futures_from_geologies,
    main,
    rollout_returns,
    sample_futures,
)
from tbmsim.actions import Plan
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.policies import UrgencyRule


@pytest.fixture(scope="module")
def config() -> SiteConfig:
    return SiteConfig()


@pytest.fixture(scope="module")
def rule() -> UrgencyRule:
    return UrgencyRule(horizon=50.0, urgency=4.0, span_bonus=25.0)


def _worn_state(seed: int) -> np.ndarray:
    life = np.random.default_rng(seed).uniform(0.0, 1.0, 41)
    life[[3, 40]] = 0.0
    return life


@pytest.mark.parametrize("mode", ["paper", "code"])
@pytest.mark.parametrize("seed", [0, 1])
def test_rollout_returns_equal_stepping_the_environment(config, rule, mode, seed):
    site = config.with_overrides(bearing_check_mode=mode)
    short = site.with_overrides(strokes_per_episode=80)
    env = CutterChangingEnv(config=short)
    env.reset(seed=seed)
    life = _worn_state(seed)
    env.state = life.copy()
    first = Plan((3,))  # leaves cutter 40 at 0 for a stroke: the -1/41 branch is exercised
    total, plan = 0.0, first
    for _ in range(80):
        _, r, *_ = env.step_plan(plan)
        total += r
        plan = rule(env.state)
    futures = futures_from_geologies(site, [env.geology])
    assert rollout_returns(life, first, futures, rule, site)[0] == pytest.approx(total, abs=1e-9)


def test_terminal_price_credits_the_life_left(config, rule):
    futures = sample_futures(config, np.random.default_rng(0), 4, 30)
    life = _worn_state(2)
    plain = rollout_returns(life, rule(life), futures, rule, config)
    priced = rollout_returns(life, rule(life), futures, rule, config, terminal_price=1.0)
    assert np.all(priced > plain)


def test_candidates_start_with_the_rule_are_distinct_and_renew_every_cutter_at_zero(config, rule):
    life = _worn_state(4)
    candidates = candidate_plans(life, rule(life), np.asarray(rule.wear))
    assert candidates[0].name == "rule" and candidates[0].plan == rule(life)
    plans = [c.plan.replace for c in candidates]
    assert len(set(plans)) == len(plans) > 3
    for plan in plans:
        assert {3, 40} <= set(plan)


def test_policy_follows_the_rule_outside_entries_and_is_a_function_of_the_observation(config, rule):
    policy = RolloutPolicy(rule, config, futures=3, horizon=20)
    assert policy(np.ones(41)) == Plan()
    life = _worn_state(5)
    assert policy(life) == policy(life)
    assert policy.stats.decisions == 2


def test_policy_overrules_a_rule_that_leaves_cutters_about_to_fail(config):
    # A rule that renews only the cutter at 0 while ten outer cutters fail in the next stroke:
    # renewing them now saves a whole entry (0.15 + span), far above the rollout noise.
    lazy = UrgencyRule(horizon=0.01, urgency=0.01, span_bonus=0.0)
    life = np.ones(41)
    life[30:40] = 0.003  # a fraction of one stroke's wear, but above the lazy horizon
    life[40] = 0.0
    policy = RolloutPolicy(lazy, config, futures=4, horizon=20, margin_se=2.0)
    assert lazy(life).replace == (40,)
    assert set(range(30, 41)) <= set(policy(life).replace)
    # A blocky break in a new cutterhead: renewing anything else only adds cost.
    fresh = np.ones(41)
    fresh[20] = 0.0
    assert policy(fresh).replace == (20,)
    assert policy.stats.overruled == 1 and policy.stats.decisions == 2


def test_oracle_rolls_out_on_the_episode_s_own_future(config, rule):
    env = CutterChangingEnv(config=config)
    env.reset(seed=7)
    for _ in range(5):
        env.step_plan(Plan())
    oracle = OracleRolloutPolicy(rule, config, env, horizon=30)
    futures = oracle._futures(env.state)
    assert futures.count == 1 and futures.horizon == 30
    assert np.array_equal(futures.wear[0], env._wear[5:35])
    blocky = [s for s in range(5, 35) if len(env._blocky_broken[s])]
    assert [5 + s for s in np.flatnonzero(futures.broken[0].any(axis=1))] == blocky


def test_cli_writes_a_paired_comparison(tmp_path):
    out = tmp_path / "improve.json"
    argv = [
        "--episodes",
        "2",
        "--futures",
        "2",
        "--horizon",
        "5",
        "--horizons",
        "50",
        "--span-horizons",
        "--life-levels",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    report = json.loads(out.read_text())
    assert report["rollout_minus_rule"]["n"] == 2
    assert report["entries_decided"] > 0
    assert set(report["chosen"]) <= {"rule", "broken", "fails<50"}
