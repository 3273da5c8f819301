"""research.experiments.oracle_narrow_check: the oracle's plan narrowed by inward moves keeps
a change only where the replayed episode gains, and the plans it returns replay to its reward."""

import pytest

from research.experiments.oracle_narrow_check import narrow_plans
from tbmsim import SiteConfig
from tbmsim.actions import Plan
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import run_episode
from tbmsim.oracle import OracleSettings, plan_episode, replay
from tbmsim.policies import best_rule

SHORT = SiteConfig(strokes_per_episode=150)


def test_the_oracles_plan_narrowed_replays_to_its_reward_and_never_loses():
    result = plan_episode(6, SHORT, OracleSettings(window=60, bound_iterations=0))
    plans, reward, tried, kept = narrow_plans(SHORT, 6, result.plans, result.reward, 2.0)
    assert reward >= result.reward and kept <= tried
    assert replay(SHORT, 6, plans) == pytest.approx(reward, abs=1e-9)
    assert (reward > result.reward) == (kept > 0)
    assert sum(len(p.moves) for p in plans) >= kept


def test_the_rules_plans_gain_from_the_same_narrowing():
    """Any plan list will do; the rule's, whose spans are wider, gains on these seeds."""
    env = CutterChangingEnv(config=SHORT)
    rule = best_rule(config=SHORT)
    gained = 0
    for seed in (1, 2, 3):
        record = run_episode(rule, env, seed)
        plans = [Plan(tuple(replaced)) for replaced in record.replaced]
        plans, reward, tried, kept = narrow_plans(SHORT, seed, plans, record.total_reward, 2.0)
        assert reward >= record.total_reward
        assert replay(SHORT, seed, plans) == pytest.approx(reward, abs=1e-9)
        gained += kept
    assert gained
