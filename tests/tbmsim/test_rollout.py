"""tbmsim.rollout: batched futures and the compiled urgency-rule rollout, checked against the
per-future Python rollout of research.improve on the same futures."""

from __future__ import annotations

import numpy as np
import pytest
from entry_support import entry_states

from research.improve import Futures as PythonFutures
from research.improve import rollout_returns
from tbmsim.actions import Plan, apply_plan
from tbmsim.candidates import Candidate, candidate_plans
from tbmsim.config import SiteConfig
from tbmsim.geology import generate_geology
from tbmsim.policies import UrgencyRule, mean_wear_per_stroke
from tbmsim.reward import bearing_failure, reward
from tbmsim.rollout import futures_rng, sample_futures, urgency_rollout_returns

PARAMS = {"horizon": 50.0, "urgency": 4.0, "span_bonus": 25.0}

SITES = {
    "default": {},
    "fast wear, 62 cutters": {"cutterhead_diameter": 12.3, "cutter_life": 40_000},
    "code bearing check, harsh": {
        "cutterhead_diameter": 3.0,
        "bearing_check_mode": "code",
        "bearing_failure_penalty": -0.5,
        "good_cutter_threshold": 0.95,
    },
}


@pytest.mark.parametrize("site", list(SITES))
@pytest.mark.parametrize("terminal_price", [0.0, 1.0])
def test_kernel_equals_the_python_rollout(site, terminal_price):
    config = SiteConfig().with_overrides(**SITES[site])
    wear = mean_wear_per_stroke(config)
    rule = UrgencyRule(wear=tuple(wear.tolist()), **PARAMS)
    for life in entry_states(config, rule, 3, seed=11):
        candidates = candidate_plans(life, rule(life), wear)
        masks = np.zeros((len(candidates), config.n_cutters), dtype=bool)
        for row, candidate in zip(masks, candidates, strict=True):
            row[list(candidate.plan.replace)] = True
        futures = sample_futures(config, futures_rng(3, life), 16, 60)
        fast = urgency_rollout_returns(life, masks, futures, PARAMS, wear, config, terminal_price)
        reference = PythonFutures(futures.wear(config), futures.broken)
        slow = np.stack(
            [
                rollout_returns(life, c.plan, reference, rule, config, terminal_price)
                for c in candidates
            ]
        )
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)


def test_futures_follow_the_geology_model():
    config = SiteConfig(cutterhead_diameter=4.0, blocky_max_cutters=3)
    futures = sample_futures(config, np.random.default_rng(0), 200, 100)
    assert futures.rotations.shape == (200, 100)
    assert futures.broken.shape == (200, 100, config.n_cutters)
    assert (futures.rotations > 0).all()
    per_event = futures.broken.sum(axis=2)
    events = per_event[per_event > 0]
    # Table 1's chances are 1-10% per stroke; each event breaks 1 to 3 distinct cutters.
    assert 0.01 < len(events) / per_event.size < 0.1
    assert set(np.unique(events)) == {1, 2, 3}
    # The same generator state gives the same futures; the state seeds its own generator.
    again = sample_futures(config, np.random.default_rng(0), 200, 100)
    np.testing.assert_array_equal(futures.rotations, again.rotations)
    life = np.linspace(0, 1, config.n_cutters)
    assert futures_rng(1, life).random() == futures_rng(1, life.copy()).random()
    assert futures_rng(1, life).random() != futures_rng(2, life).random()


def test_futures_are_drawn_like_episodes():
    """The batched walks give the penetration of :func:`tbmsim.geology.generate_geology`:
    the same median and quartiles (the mean is dominated by the rare Jv near 0)."""
    config = SiteConfig(strokes_per_episode=100)
    futures = sample_futures(config, np.random.default_rng(5), 2000, 100)
    batched = config.stroke_length * 1000.0 / futures.rotations
    episodes = np.concatenate(
        [generate_geology(config, np.random.default_rng(s)).penetration for s in range(2000)]
    )
    quartiles = [25, 50, 75]
    np.testing.assert_allclose(
        np.percentile(batched, quartiles), np.percentile(episodes, quartiles), rtol=0.05
    )


def test_bad_shapes_are_refused():
    config = SiteConfig()
    futures = sample_futures(config, np.random.default_rng(0), 2, 5)
    with pytest.raises(ValueError, match="41 cutters"):
        urgency_rollout_returns(
            np.ones(40), np.zeros((1, 40), bool), futures, PARAMS, np.ones(41), config
        )
    with pytest.raises(ValueError, match="at least 1"):
        sample_futures(config, np.random.default_rng(0), 0, 5)


def _end_aware_returns(life, first_plan, futures, rule, config, strokes_left):
    """One future at a time, in plain Python: the first plan, then at every later entry the
    urgency rule looking ahead the lesser of its horizon and the strokes left to the end."""
    wear = futures.wear(config)
    count, strokes, _ = wear.shape
    totals = np.zeros(count)
    for k in range(count):
        state = np.asarray(life, dtype=np.float64).copy()
        for s in range(strokes):
            totals[k] += 1.0
            if s == 0 or (state <= 0.0).any():
                ahead = min(rule.horizon, strokes_left - s)
                plan = first_plan if s == 0 else rule.model_copy(update={"horizon": ahead})(state)
                outcome = apply_plan(state, plan)
                hit = futures.broken[k, s - 1].nonzero()[0] if s > 0 else ()
                failed = len(hit) > 0 and bearing_failure(outcome.state, hit)
                totals[k] += reward(outcome.state, outcome.replaced, outcome.moved, failed,
                                    config) - 1.0
                state = outcome.state
            state = np.maximum(state - wear[k, s], 0.0)
            state[futures.broken[k, s]] = 0.0
    return totals


@pytest.mark.parametrize("strokes_left", [7, 30, 60, 10**6])
def test_near_the_drives_end_the_rollouts_rule_looks_no_further_than_the_end(strokes_left):
    """``strokes_left``: the kernel equals the end-aware rule played in Python; a drive ending
    beyond the futures and the rule's horizon changes nothing."""
    config = SiteConfig()
    wear = mean_wear_per_stroke(config)
    rule = UrgencyRule(wear=tuple(wear.tolist()), **PARAMS)
    # Cutter 7 at 0 now, cutter 20 failing in about 3 strokes, cutters 21..25 in about 20: at
    # the entry cutter 20 makes, the rule renews 21..25 too unless the drive ends first.
    life = np.full(config.n_cutters, 0.9)
    life[7] = 0.0
    life[20] = 2.5 * wear[20]
    life[21:26] = 20 * wear[21:26]
    candidates = [Candidate("7", Plan.build(replace=[7])), Candidate("7, 20", Plan.build(
        replace=[7, 20]))]
    masks = np.zeros((len(candidates), config.n_cutters), dtype=bool)
    for row, candidate in zip(masks, candidates, strict=True):
        row[list(candidate.plan.replace)] = True
    futures = sample_futures(config, futures_rng(4, life), 12, min(strokes_left, 60))
    fast = urgency_rollout_returns(
        life, masks, futures, PARAMS, wear, config, strokes_left=strokes_left
    )
    slow = np.stack([
        _end_aware_returns(life, c.plan, futures, rule, config, strokes_left) for c in candidates
    ])
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    unaware = urgency_rollout_returns(life, masks, futures, PARAMS, wear, config)
    if strokes_left >= 60 + PARAMS["horizon"]:
        np.testing.assert_array_equal(fast, unaware)
    elif strokes_left <= 30:
        # Renewing cutter 7 alone: the entry at cutter 20 renews 21..25 only where the drive
        # goes on beyond them, which a drive ending sooner does not pay for.
        assert fast[0].mean() > unaware[0].mean()
    with pytest.raises(ValueError, match="strokes_left"):
        urgency_rollout_returns(life, masks, futures, PARAMS, wear, config, strokes_left=0)
