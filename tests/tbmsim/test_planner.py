"""tbmsim.planner: the rollout planner of entry states (docs/agent.md 5.1 over the kernel)."""

from __future__ import annotations

import numpy as np
import pytest
from entry_support import entry_states

from tbmsim.actions import Plan, encode
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import VALIDATION_SEED_BASE, evaluate
from tbmsim.narrowing import narrow_span
from tbmsim.planner import PlannerPolicy, RolloutPlanner
from tbmsim.policies import ThresholdRule, UrgencyRule, best_rule, mean_wear_per_stroke
from tbmsim.rollout import sample_futures, urgency_rollout_returns

# A small head whose cutters wear out in a few dozen strokes: many entries per short episode.
TINY = SiteConfig(cutterhead_diameter=2.0, cutter_life=6_000, strokes_per_episode=150)


def _tiny_rule() -> UrgencyRule:
    return UrgencyRule.for_site(TINY, horizon=10, urgency=2, span_bonus=5)


def test_the_choice_is_a_function_of_the_state_and_the_seed():
    config = SiteConfig()
    rule = best_rule(config=config)
    states = entry_states(config, rule, 6, seed=3)
    first = RolloutPlanner(rule, config, futures=64, seed=7)
    again = RolloutPlanner(rule, config, futures=64, seed=7)
    for life in states:
        a, b = first.decide(life), again.decide(life.copy())
        assert a is not None and b is not None
        assert a.plan == b.plan and a.chosen == b.chosen
        assert [c.advantage for c in a.candidates] == [c.advantage for c in b.candidates]
    # Another seed draws other futures: the advantages differ (the plans may agree).
    other = RolloutPlanner(rule, config, futures=64, seed=8).decide(states[0])
    assert [c.advantage for c in other.candidates[1:]] != [
        c.advantage for c in first.decide(states[0]).candidates[1:]
    ]


def test_every_plan_is_valid_and_renews_every_cutter_at_zero():
    config = SiteConfig()
    rule = best_rule(config=config)
    planner = RolloutPlanner(rule, config, futures=32)
    env = CutterChangingEnv(config=config)
    for life in entry_states(config, rule, 8, seed=3):
        decision = planner.decide(life)
        assert decision is not None
        assert decision.candidates[0].candidate.name == "rule"
        assert decision.candidates[0].candidate.plan == rule(life)
        assert decision.candidates[0].advantage == 0.0
        # The chosen candidate's plan, its span narrowed by moves (the default, narrow_span).
        assert planner.narrow_span
        assert decision.plan == narrow_span(
            life, decision.candidates[decision.chosen].candidate.plan, config,
            planner.terminal_price,
        )
        zeros = set(np.flatnonzero(life <= 0).tolist())
        served = {*decision.plan.replace, *(m.target for m in decision.plan.moves)}
        assert zeros <= served
        for scored in decision.candidates:
            plan = scored.candidate.plan
            plan.validate(config.n_cutters)
            assert not plan.moves
            assert zeros <= set(plan.replace)
            assert np.isfinite(scored.advantage) and scored.standard_error >= 0
        # The chosen plan beats the rule's by the margin on its own futures, or is the rule's.
        chosen = decision.candidates[decision.chosen]
        if decision.overrules_rule:
            assert chosen.advantage > planner.margin_se * chosen.standard_error
        env.reset(seed=0)
        env.state = life.copy()
        _, reward, *_ = env.step_plan(decision.plan)
        assert np.isfinite(reward) and reward > 0


def test_outside_entry_states_there_is_nothing_to_decide():
    config = SiteConfig()
    rule = best_rule(config=config)
    planner = RolloutPlanner(rule, config, futures=8)
    life = np.full(config.n_cutters, 0.01)
    assert planner.decide(life) is None
    assert planner(life) == rule(life) == Plan()
    policy = PlannerPolicy(planner, lambda obs: Plan.build(replace=[3]))
    assert policy(life) == Plan.build(replace=[3])
    assert policy.decisions == 0


def test_the_candidate_families_scale_with_the_sites_rule():
    """The default site's rule (horizon 50) gets the families they were chosen with there; a
    site whose rule looks a few strokes ahead gets families of a few strokes."""
    default = RolloutPlanner(best_rule(config=SiteConfig()), SiteConfig())
    assert default.horizons == (25.0, 50.0, 100.0, 200.0)
    assert default.span_horizons == (100.0, 300.0)
    fast = RolloutPlanner(_tiny_rule(), TINY)
    assert fast.horizons == (5.0, 10.0, 20.0, 40.0) and fast.span_horizons == (20.0, 60.0)
    given = RolloutPlanner(_tiny_rule(), TINY, horizons=(7,), span_horizons=())
    assert given.horizons == (7.0,) and given.span_horizons == ()
    assert fast.describe()["horizons"] == [5.0, 10.0, 20.0, 40.0]


def test_the_planner_only_takes_the_urgency_rule_and_sane_settings():
    config = SiteConfig()
    with pytest.raises(TypeError, match="urgency rule"):
        RolloutPlanner(ThresholdRule(), config)
    rule = best_rule(config=config)
    with pytest.raises(ValueError, match="futures"):
        RolloutPlanner(rule, config, futures=1)
    with pytest.raises(ValueError, match="margin_se"):
        RolloutPlanner(rule, config, margin_se=-1)
    with pytest.raises(ValueError, match="cutters"):
        RolloutPlanner(rule, SiteConfig(cutterhead_diameter=2.0))


def test_the_chosen_plan_is_no_worse_than_the_rules_on_fresh_futures():
    """In expectation at each state: on 4000 futures the planner never saw, the chosen plan's
    mean return is not below the rule's plan's by more than 3 standard errors."""
    rule = _tiny_rule()
    wear = mean_wear_per_stroke(TINY)
    params = {"horizon": rule.horizon, "urgency": rule.urgency, "span_bonus": rule.span_bonus}
    planner = RolloutPlanner(rule, TINY, futures=256, horizon=60)
    rng = np.random.default_rng(12345)
    overruled = 0
    for life in entry_states(TINY, rule, 25, seed=3):
        decision = planner.decide(life)
        if not decision.overrules_rule:
            continue
        overruled += 1
        masks = np.zeros((2, TINY.n_cutters), dtype=bool)
        masks[0, list(decision.candidates[0].candidate.plan.replace)] = True
        masks[1, list(decision.plan.replace)] = True
        futures = sample_futures(TINY, rng, 4000, 60)
        returns = urgency_rollout_returns(life, masks, futures, params, wear, TINY, 1.0)
        gain = returns[1] - returns[0]
        assert gain.mean() > -3 * gain.std(ddof=1) / np.sqrt(len(gain))
    assert overruled > 0


def test_on_a_tiny_site_the_planner_is_at_least_as_good_as_the_rule():
    rule = _tiny_rule()
    planner = PlannerPolicy(RolloutPlanner(rule, TINY, futures=128, horizon=60), rule)
    episodes = 12
    base = evaluate(rule, TINY, episodes=episodes, seed=VALIDATION_SEED_BASE)
    planned = evaluate(planner, TINY, episodes=episodes, seed=VALIDATION_SEED_BASE)
    assert planner.decisions > episodes
    assert planned.reward.mean >= base.reward.mean


def test_the_drive_end_cuts_the_futures_and_the_policy_counts_the_strokes_left():
    config = SiteConfig()
    rule = best_rule(config=config)
    planner = RolloutPlanner(rule, config, futures=64)
    life = entry_states(config, rule, 1, seed=3)[0]
    going_on = planner.decide(life)
    # Beyond the horizon the drive's end changes nothing; within it the futures are cut there.
    assert planner.decide(life, strokes_left=planner.horizon) == going_on
    last = planner.decide(life, strokes_left=1)
    assert last is not None and last.plan.replace == tuple(np.flatnonzero(life <= 0.0))
    with pytest.raises(ValueError, match="strokes_left"):
        planner.decide(life, strokes_left=0)
    # With an end horizon beyond the horizon, a drive ending within it is planned to its end.
    longer = RolloutPlanner(rule, config, futures=64, end_horizon=2 * planner.horizon)
    assert longer.decide(life, strokes_left=2 * planner.horizon) == going_on
    to_the_end = longer.decide(life, strokes_left=planner.horizon + 20)
    assert [c.advantage for c in to_the_end.candidates] != [
        c.advantage for c in going_on.candidates
    ]
    with pytest.raises(ValueError, match="end_horizon"):
        RolloutPlanner(rule, config, end_horizon=0)

    seen: list[int | None] = []

    class Recording(RolloutPlanner):
        def decide(self, life, rule_plan=None, extra=(), previous=None, strokes_left=None):
            seen.append(strokes_left)
            return super().decide(life, rule_plan, extra, previous, strokes_left)

    site = TINY
    tiny = Recording(_tiny_rule(), site, futures=16, horizon=20)
    for drive_end, expected in ((False, None), (True, "counted")):
        seen.clear()
        policy = PlannerPolicy(tiny, tiny.rule, drive_end=drive_end)
        env = CutterChangingEnv(config=site)
        for seed in (0, 1):  # reset starts the count again
            policy.reset()
            observation, _ = env.reset(seed=seed)
            strokes_left = []
            for stroke in range(site.strokes_per_episode):
                if observation.min() <= 0.0:
                    strokes_left.append(site.strokes_per_episode - stroke)
                observation, *_ = env.step(encode(policy(observation), site.n_cutters))
            recorded, seen[:] = seen[:], []
            assert len(recorded) == len(strokes_left) > 0
            assert recorded == (strokes_left if expected else [None] * len(strokes_left))
