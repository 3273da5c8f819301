import numpy as np
import pytest
import yaml

from tbmsim import CutterChangingEnv, Plan, SiteConfig, encode
from tbmsim.evaluation import evaluate, paired_difference, run_episode
from tbmsim.policies import (
    NeverAct,
    ReplaceBroken,
    ThresholdMoveRule,
    ThresholdRule,
    WearForecastRule,
    best_rule,
    load_rule_settings,
    make_rule,
    rule_policies,
)
from tbmsim.reference import LoopStroke

SHORT = SiteConfig(strokes_per_episode=300)


def test_threshold_rule_plans():
    rule = ThresholdRule(x=0.0, y=0.5)
    life = np.full(41, 0.8)
    assert rule(life).is_empty
    life[[3, 30]] = [0.0, 0.4]
    assert rule(life) == Plan(replace=(3, 30))
    assert ThresholdRule(x=None, k=41, y=0.5)(life) == Plan(replace=(3, 30))
    assert ThresholdRule(x=None, k=40, y=0.5)(life).is_empty


def test_move_rule_moves_outer_worn_cutter_onto_worse_inner_one():
    life = np.full(41, 0.9)
    life[[2, 40]] = [0.0, 0.35]
    plan = ThresholdMoveRule(x=0.0, y=0.5, move_min=0.3)(life)
    assert plan.replace == ()
    assert [(m.source, m.target) for m in plan.moves] == [(40, 2)]
    encode(plan, 41)  # a valid plan


def test_wear_forecast_rule_replaces_fast_wearing_cutters():
    rule = WearForecastRule(x=0.0, horizon=10)
    life = np.linspace(1.0, 0.5, 41)
    rule.reset()
    assert rule(life).is_empty
    worn = life - np.arange(41) * 0.002  # wear grows with radius
    worn[5] = 0.0
    plan = rule(worn)
    assert 5 in plan.replace and 40 in plan.replace and 0 not in plan.replace


@pytest.mark.parametrize(
    ("policy", "low", "high"),
    [(NeverAct(), -300, 0), (ReplaceBroken(), 270, 300), (ThresholdRule(), 290, 300)],
)
def test_rules_on_seeded_episodes(policy, low, high):
    result = evaluate(policy, SHORT, episodes=3, seed=0)
    assert low < result.reward.mean < high
    assert len(result.episode_reward) == 3
    again = evaluate(policy, SHORT, episodes=3, seed=0)
    assert again.episode_reward == result.episode_reward


def test_threshold_rule_never_leaves_a_broken_cutter_after_acting():
    result = evaluate(ThresholdRule(), SHORT, episodes=3, seed=10)
    assert result.broken.mean == 0.0
    assert result.bearing_failures_stat.max == 0


def test_evaluation_columns_are_consistent():
    env = CutterChangingEnv(config=SHORT)
    record = run_episode(ThresholdRule(), env, seed=4)
    result = evaluate(ThresholdRule(), SHORT, episodes=1, seed=4)
    assert result.episode_reward[0] == pytest.approx(record.total_reward)
    assert result.entries[0] == record.entries
    assert result.replaced_per_stroke[0] == pytest.approx(sum(map(len, record.replaced)) / 300)


def test_paired_difference():
    a = evaluate(ThresholdRule(), SHORT, episodes=5, seed=0)
    b = evaluate(ReplaceBroken(), SHORT, episodes=5, seed=0)
    diff = paired_difference(a, b)
    assert diff["low"] < diff["mean"] < diff["high"]
    assert diff["mean"] == pytest.approx(a.reward.mean - b.reward.mean)
    c = evaluate(ThresholdRule(), SHORT, episodes=5, seed=1)
    with pytest.raises(ValueError, match="same seeds"):
        paired_difference(a, c)


def test_vectorised_env_matches_loop_reference_on_random_actions():
    env = CutterChangingEnv(config=SHORT)
    env.reset(seed=21)
    loop = LoopStroke(env.config, env.geology)
    rng = np.random.default_rng(21)
    for _ in range(300):
        # a mix of sparse plans and dense random rows, both through the paper's encoding
        if rng.random() < 0.5:
            action = rng.uniform(-1, 1, 1681).astype(np.float32)
        else:
            action = np.where(rng.random(1681) < 0.01, 1.0, -1.0).astype(np.float32)
        obs, r, *_ = env.step(action)
        assert loop.step(action) == pytest.approx(r, abs=1e-12)
        np.testing.assert_allclose(env.state, loop.state, rtol=0, atol=1e-12)


def test_rule_settings_file_is_loadable_and_best_rule_is_a_rule(tmp_path):
    settings = load_rule_settings()
    for kind, params in settings.items():
        make_rule(kind, **params)
    assert len(rule_policies()) == 6
    custom = tmp_path / "rules.yaml"
    custom.write_text(
        yaml.safe_dump({"best": "threshold", "rules": {"threshold": {"params": {"y": 0.6}}}})
    )
    assert best_rule(custom) == ThresholdRule(y=0.6)
    assert best_rule(tmp_path / "missing.yaml") == ThresholdRule(x=0.0, k=0, y=0.5)
    with pytest.raises(ValueError, match="unknown rule"):
        make_rule("clairvoyant")


def test_remember_hands_the_forecast_rule_the_machines_last_state():
    rule = WearForecastRule(x=0.0, horizon=10)
    assert rule.uses_history and not ThresholdRule.uses_history
    previous = np.linspace(1.0, 0.5, 41)
    worn = previous - np.arange(41) * 0.002
    worn[5] = 0.0
    rule.reset()
    rule.remember(previous)
    assert 40 in rule(worn).replace
    rule.reset()  # without history it has no wear rate: only the broken cutter
    assert rule(worn).replace == (5,)
    ThresholdRule().remember(previous)  # a rule without memory accepts and ignores it


def test_urgency_rule_bundles_worn_cutters_only_when_they_are_urgent():
    from tbmsim.policies import UrgencyRule, mean_wear_per_stroke

    wear = mean_wear_per_stroke(SiteConfig(), episodes=5)
    assert wear[-1] > wear[0] > 0  # outer cutters wear faster
    rule = UrgencyRule(horizon=50, urgency=6, span_bonus=0, wear=tuple(wear.tolist()))
    life = np.ones(41)
    assert rule(life).is_empty  # nothing broken: no entry
    life[3] = 0.0
    life[40] = wear[40] * 20  # fails in 20 strokes: inside the horizon, not urgent
    assert rule(life) == Plan(replace=(3,))
    life[40] = wear[40] * 3  # fails in 3 strokes: urgent, taken along
    assert rule(life) == Plan(replace=(3, 40))
    # with a span bonus a bundle that adds no span is taken along even when not urgent
    life[40], life[39] = 0.0, wear[39] * 20
    generous = UrgencyRule(horizon=50, urgency=6, span_bonus=30, wear=tuple(wear.tolist()))
    assert generous(life) == Plan(replace=(3, 39, 40))


def _urgency_spelled_out(rule, life: np.ndarray) -> Plan:
    """The urgency rule as its docstring words it, in numpy (the rule itself is compiled)."""
    wear = np.asarray(rule.wear)
    if life.min() > 0:
        return Plan()
    broken = life <= 0
    worn = ~broken & (life < np.minimum(wear * rule.horizon, 1.0))
    if worn.any():
        soonest = float((life[worn] / wear[worn]).min())
        both = np.flatnonzero(broken | worn)
        alone = np.flatnonzero(broken)
        extra_span = (both.max() - both.min()) - (alone.max() - alone.min())
        if soonest >= rule.urgency + rule.span_bonus * (1 - extra_span / len(life)):
            worn[:] = False
    return Plan(tuple(np.flatnonzero(broken | worn).tolist()))


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"horizon": 25, "urgency": 2, "span_bonus": 0},
        {"horizon": 200, "urgency": 30, "span_bonus": 60},
    ],
)
def test_the_compiled_urgency_rule_is_the_rule_spelled_out(params):
    from tbmsim.policies import UrgencyRule, mean_wear_per_stroke

    wear = tuple(mean_wear_per_stroke(SiteConfig(), episodes=5).tolist())
    rule = UrgencyRule(wear=wear, **params)
    rng = np.random.default_rng(11)
    taken_along = 0
    for _ in range(2000):
        life = rng.uniform(0.0, 0.3, 41) ** rng.uniform(0.5, 2.0)
        life[rng.random(41) < 0.05] = 0.0
        expected = _urgency_spelled_out(rule, life)
        assert rule(life) == expected
        taken_along += len(expected.replace) > int(np.count_nonzero(life <= 0))
    assert taken_along > 100  # the bundling branch is exercised, not only the broken cutters


def test_site_rules_use_the_sites_cutters():
    from tbmsim.policies import UrgencyRule

    small = SiteConfig(cutterhead_diameter=4.0, strokes_per_episode=50)
    rule = make_rule("urgency", small, horizon=40)
    assert isinstance(rule, UrgencyRule) and len(rule.wear) == small.n_cutters == 21
    assert len(best_rule(config=small)(np.ones(21)).replace) == 0
    with pytest.raises(ValueError, match="cutters"):
        UrgencyRule()(np.zeros(21))  # the default site's wear does not fit 21 cutters
