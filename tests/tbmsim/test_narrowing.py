"""tbmsim.narrowing: an entry's span narrowed by handing inner renewals to cutters moved in."""

from __future__ import annotations

import numpy as np
import pytest
from entry_support import entry_states

from tbmsim.actions import Move, Plan, apply_plan
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.narrowing import narrow_span
from tbmsim.planner import RolloutPlanner
from tbmsim.policies import best_rule
from tbmsim.reward import reward

CONFIG = SiteConfig()


def _stroke_reward(life: np.ndarray, plan: Plan) -> float:
    outcome = apply_plan(life, plan)
    return reward(outcome.state, outcome.replaced, outcome.moved_inward, False, CONFIG)


def _gauge_and_centre() -> np.ndarray:
    """Blocky rock broke cutter 2 near the centre and 30 near the gauge; cutter 28 is worn."""
    life = np.full(CONFIG.n_cutters, 0.8)
    life[[2, 30]] = 0.0
    life[28] = 0.6
    return life


def test_the_centre_renewal_goes_to_a_cutter_moved_in_and_the_stroke_pays_less():
    life = _gauge_and_centre()
    plan = Plan((2, 28, 30))
    narrowed = narrow_span(life, plan, CONFIG, life_price=2.0)
    assert narrowed == Plan((30,), (Move(28, 2),))
    after = apply_plan(life, narrowed).state
    assert after[2] == pytest.approx(0.6)  # the used cutter from 28, at a slow-wearing radius
    assert after[28] == after[30] == 1.0
    # The reward (docs/model.md, 6.1): the span is 30 - 28 instead of 30 - 2, at a move's price
    # over 28's and 2's replacements.
    w, c_w = CONFIG.cutter_weight_list, CONFIG.cutter_weight_sum
    expected = CONFIG.gamma * 26 / CONFIG.n_cutters - (
        CONFIG.beta * w[28] - CONFIG.alpha * (w[28] + w[2])
    ) / c_w
    assert _stroke_reward(life, narrowed) - _stroke_reward(life, plan) == pytest.approx(expected)


def test_a_cutter_the_plan_leaves_alone_can_be_the_source():
    life = _gauge_and_centre()
    life[28] = 0.0  # broken as well: 29, inside the rest of the span, is the one to move in
    narrowed = narrow_span(life, Plan((2, 28, 30)), CONFIG, life_price=2.0)
    assert narrowed == Plan((28, 30), (Move(29, 2),))
    assert apply_plan(life, narrowed).state[[2, 29]].tolist() == [0.8, 1.0]
    # Nothing inside the rest of the span with life left to move in: the plan stays.
    assert narrow_span(life, Plan((2, 30)), CONFIG, 2.0) == Plan((2, 30))


def test_life_priced_high_keeps_a_nearly_dead_cutter_from_the_centre():
    life = _gauge_and_centre()
    life[28] = 0.001
    life[29] = 0.0  # 28 is the only source
    plan = Plan((2, 28, 29, 30))
    assert narrow_span(life, plan, CONFIG, life_price=0.0) == Plan((29, 30), (Move(28, 2),))
    assert narrow_span(life, plan, CONFIG, life_price=100.0) == plan


@pytest.mark.parametrize(
    "plan",
    [Plan(()), Plan((5,)), Plan((29, 30)), Plan((30,), (Move(28, 2),))],
    ids=["nothing", "one", "adjacent", "moves-already"],
)
def test_plans_with_nothing_to_narrow_stay_as_they_are(plan):
    life = _gauge_and_centre()
    life[[5, 29]] = 0.0
    assert narrow_span(life, plan, CONFIG, 2.0) is plan


def test_bad_arguments_are_refused():
    life = _gauge_and_centre()
    with pytest.raises(ValueError, match="life_price"):
        narrow_span(life, Plan((2, 28, 30)), CONFIG, -1.0)
    with pytest.raises(ValueError, match="41 values"):
        narrow_span(life[:5], Plan((2, 3)), CONFIG, 2.0)


def test_on_the_rules_entries_every_cutter_at_0_is_served_and_no_span_widens():
    rule = best_rule(config=CONFIG)
    narrowed_any = 0
    for life in entry_states(CONFIG, rule, 60, seed=11):
        plan = rule(life)
        narrowed = narrow_span(life, plan, CONFIG, 2.0)
        after = apply_plan(life, narrowed)
        assert after.state.min() > 0.0  # no cutter left at 0, so no bearing failure
        assert max(narrowed.acted_on) - min(narrowed.acted_on) <= max(plan.acted_on) - min(
            plan.acted_on
        )
        if narrowed != plan:
            narrowed_any += 1
            assert all(m.target < m.source for m in narrowed.moves)
            assert len(narrowed.replace) + len(narrowed.moves) <= len(plan.replace)
    assert narrowed_any  # the states include entries it narrows


def test_the_planner_narrows_its_chosen_plan_where_asked():
    rule = best_rule(config=CONFIG)
    life = _gauge_and_centre()
    life[28] = 0.02  # worn out within the rule's horizon: every candidate renews it
    plain = RolloutPlanner(rule, CONFIG, futures=32, narrow_span=False).decide(life)
    narrowing = RolloutPlanner(rule, CONFIG, futures=32, narrow_span=True)
    decision = narrowing.decide(life)
    assert plain is not None and decision is not None
    assert not plain.narrowed and plain.plan == plain.candidates[plain.chosen].candidate.plan
    # The same candidates and choice; the plan is the chosen one, narrowed.
    assert [c.candidate for c in decision.candidates] == [c.candidate for c in plain.candidates]
    assert decision.chosen == plain.chosen
    assert decision.narrowed and decision.plan.moves
    assert decision.plan == narrow_span(life, plain.plan, CONFIG, narrowing.terminal_price)
    assert narrowing.describe()["narrow_span"] is True
    # Listed only where on: the measurements of the planner without it still match it.
    assert "narrow_span" not in RolloutPlanner(rule, CONFIG, narrow_span=False).describe()
    assert RolloutPlanner(rule, CONFIG).narrow_span  # the default since the held-out run


def test_a_narrowed_plan_plays_in_the_environment():
    env = CutterChangingEnv(config=CONFIG)
    env.reset(seed=5)
    env.state[:] = _gauge_and_centre()
    narrowed = narrow_span(env.state.copy(), Plan((2, 28, 30)), CONFIG, 2.0)
    _, r, _, _, info = env.step_plan(narrowed)
    assert info["moves"] and r == pytest.approx(_stroke_reward(_gauge_and_centre(), narrowed))
