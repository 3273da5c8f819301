"""The planner's causal extensions (issue 19, item 3): futures that start in the ground the last
stroke's wear shows, filled-span candidates, and extra candidates such as the model's plan."""

from __future__ import annotations

import numpy as np

from tbmsim.actions import Plan
from tbmsim.candidates import candidate_plans, family_names
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from tbmsim.planner import PlannerPolicy, RolloutPlanner
from tbmsim.policies import best_rule
from tbmsim.rollout import _penetration, ground_positions, last_rotations, sample_futures


def _bored(config: SiteConfig, seed: int, strokes: int):
    """(life before the plan, life after the stroke, info) of a few strokes that renew only
    the cutters at 0."""
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=seed)
    out = []
    for _ in range(strokes):
        zero = tuple(np.flatnonzero(life <= 0).tolist())
        before = np.asarray(life, dtype=np.float64).copy()
        life, _, _, _, info = env.step_plan(Plan.from_sorted(zero))
        out.append((before, np.asarray(life, dtype=np.float64).copy(), info))
    return out


def test_the_last_strokes_rotations_are_read_from_its_wear():
    config = SiteConfig()
    for before, after, info in _bored(config, 11, 60):
        rotations = last_rotations(config, before, after)
        assert rotations is not None
        truth = config.stroke_length / (info["penetration"] / 1000.0)
        assert abs(rotations - truth) <= 1e-3 * truth
    assert last_rotations(config, None, after) is None
    # Nothing wore (every cutter renewed or at 0): nothing to read.
    assert last_rotations(config, np.zeros(config.n_cutters), np.ones(config.n_cutters)) is None


def test_the_inferred_ground_gives_the_rotations_seen_and_the_true_ground_is_among_it():
    config = SiteConfig()
    for before, after, info in _bored(config, 12, 40):
        rotations = last_rotations(config, before, after)
        jv, ucs = ground_positions(config, rotations, np.linspace(0.0, 1.0, 33))
        assert np.all((jv >= 0) & (jv <= 1) & (ucs >= 0) & (ucs <= 1))
        target = config.stroke_length * 1000.0 / rotations
        np.testing.assert_allclose(_penetration(config, jv, ucs), target, rtol=1e-6)
        true_jv = (info["jv"] - config.jv_low) / (config.jv_high - config.jv_low)
        assert jv.min() - 1e-6 <= true_jv <= jv.max() + 1e-6


def test_futures_from_the_ground_start_near_it_and_fresh_ones_do_not_change():
    config = SiteConfig()
    rng = np.random.default_rng
    fresh = sample_futures(config, rng(1), 64, 20)
    again = sample_futures(config, rng(1), 64, 20, None)
    np.testing.assert_array_equal(fresh.rotations, again.rotations)
    np.testing.assert_array_equal(fresh.broken, again.broken)
    before, after, _ = _bored(config, 13, 5)[-1]
    rotations = last_rotations(config, before, after)
    grounded = sample_futures(config, rng(1), 256, 20, rotations)
    # One walk step (0.05 of each range) from the ground seen: the first stroke's rotations
    # stay close to it, fresh futures spread over the whole site.
    first = np.abs(grounded.rotations[:, 0] / rotations - 1)
    assert np.median(first) < 0.2
    assert np.median(np.abs(fresh.rotations[:, 0] / rotations - 1)) > np.median(first)


def test_fill_candidates_fill_the_span_of_the_soon_failing_cutters():
    life = np.array([0.5, 0.02, 0.0, 0.3, 0.05, 0.9, 0.04])
    wear = np.full(7, 0.01)
    rule = Plan.from_sorted((2,))
    plain = candidate_plans(life, rule, wear, (10,), (), ())
    filled = candidate_plans(life, rule, wear, (10,), (), (), ((3, 60), (10, 40)))
    assert [c.name for c in plain] == [c.name for c in filled[: len(plain)]]
    by_name = {c.name: c.plan.replace for c in filled}
    # Failing within 3 strokes: cutters 1 (2 strokes) and 2 (at 0); inside [1, 2] nothing else.
    assert by_name["fails<3 fill<60"] == (1, 2)
    # Failing within 10: 1, 2, 4, 6 -> span [1, 6]; within it 3 fails within 40 strokes, 5 not.
    assert "fails<10 fill<40" not in by_name or by_name["fails<10 fill<40"] == (1, 2, 3, 4, 6)
    assert family_names((10,), (), (), ((3, 60),)) == ["broken", "fails<10", "fails<3 fill<60"]
    # Without fills, the families (and a CriticRule's) are as before.
    assert family_names((10,), (100,), (0.5,)) == ["broken", "fails<10", "span fails<100",
                                                   "life<0.5"]


def test_extra_candidates_and_the_planner_policy_with_ground_and_the_model_plan():
    config = SiteConfig()
    rule = best_rule(config=config)
    planner = RolloutPlanner(rule, config, futures=32, ground=True)
    assert planner.describe()["ground"] is True
    env = CutterChangingEnv(config=config)
    life, _ = env.reset(seed=21)
    previous = None
    checked = 0
    while checked < 3:
        if life.min() <= 0:
            every = Plan.from_sorted(tuple(range(config.n_cutters)))
            decision = planner.decide(life, extra=(("all", every),), previous=previous)
            names = [c.candidate.name for c in decision.candidates]
            assert "all" in names
            again = planner.decide(life.copy(), extra=(("all", every),), previous=previous)
            assert again.plan == decision.plan
            checked += 1
        previous = np.asarray(life, dtype=np.float64).copy()
        life, _, _, _, _ = env.step_plan(rule(life))

    calls = []

    def elsewhere(observation):
        calls.append(float(np.min(observation)))
        return rule(observation)

    policy = PlannerPolicy(planner, elsewhere, offer_elsewhere=True)
    policy.reset()
    life, _ = env.reset(seed=22)
    for _ in range(150):
        plan = policy(life)
        zero = set(np.flatnonzero(life <= 0).tolist())
        assert zero <= set(plan.replace)
        life, _, _, _, _ = env.step_plan(plan)
    assert policy.decisions > 0
    # The model is asked at entries too, for its plan.
    assert any(v <= 0 for v in calls)
