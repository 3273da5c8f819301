"""tbmsim.rollout's critic continuation: the compiled rollout whose first entries after the
candidate's stroke take a candidate critic's plan, checked against a plain-Python rollout that
asks :class:`tbmsim.candidates.CriticRule` itself on the same futures (tiny sites, a small
random critic)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from entry_support import entry_states

from tbmsim.actions import apply_plan
from tbmsim.candidates import CandidateCritic, CriticRule, candidate_plans, family_names
from tbmsim.checkpoint.features import build_observation, site_mean_wear
from tbmsim.config import SiteConfig
from tbmsim.planner import RolloutPlanner
from tbmsim.policies import UrgencyRule
from tbmsim.reward import bearing_failure, reward
from tbmsim.rollout import (
    critic_continuation,
    futures_rng,
    sample_futures,
    urgency_rollout_returns,
)

PARAMS = {"horizon": 50.0, "urgency": 4.0, "span_bonus": 25.0}
FAMILIES = {"horizons": (25.0, 50.0, 100.0), "span_horizons": (100.0,), "life_levels": (0.5,)}
FEATURES = ("cutter_life", "rule_plan", "strokes_left")


def _critic_rule(config: SiteConfig, seed: int, features=FEATURES) -> CriticRule:
    wear = site_mean_wear(config)
    rule = UrgencyRule(wear=tuple(wear.tolist()), **PARAMS)
    names = family_names(**FAMILIES)
    torch.manual_seed(seed)
    network = CandidateCritic(config.n_cutters * len(features), len(names), hidden=8)
    with torch.no_grad():
        for p in network.parameters():
            p.mul_(3.0)  # spread the predictions, so that some families win and some do not

    def inputs(life, rule_plan):
        return build_observation(features, life, wear=wear, rule=lambda _state: rule_plan)

    return CriticRule(
        rule, network, names, margin=0.05, wear=wear, input_features=features,
        critic_inputs=inputs, **FAMILIES,
    )


def _python_returns(life, plan, futures, critic, config, critic_entries, terminal_price):
    """Plan now, then per future the critic at its first ``critic_entries`` entries and the
    rule after them: one future at a time, in Python."""
    wear = futures.wear(config)
    out = []
    for k in range(futures.count):
        state = np.array(life, dtype=np.float64)
        total, entries = 0.0, 0
        for s in range(futures.horizon):
            total += 1.0
            if s == 0 or state.min() <= 0.0:
                if s == 0:
                    chosen = plan
                else:
                    chosen = critic(state) if entries < critic_entries else critic.rule(state)
                    entries += 1
                outcome = apply_plan(state, chosen)
                hit = futures.broken[k, s - 1].nonzero()[0] if s > 0 else ()
                failed = len(hit) > 0 and bearing_failure(outcome.state, hit)
                total += reward(outcome.state, outcome.replaced, outcome.moved, failed, config)
                total -= 1.0
                state = outcome.state
            state = np.maximum(state - wear[k, s], 0.0)
            state[futures.broken[k, s]] = 0.0
        if terminal_price:
            price = terminal_price * config.alpha * config.cutter_weights
            total += float(state @ (price / config.cutter_weight_sum))
        out.append(total)
    return np.array(out)


@pytest.mark.parametrize("critic_entries", [1, 3, 1000])
def test_critic_continuation_equals_the_python_rollout(critic_entries):
    config = SiteConfig(cutterhead_diameter=2.0, cutter_life=60_000)
    critic = _critic_rule(config, seed=critic_entries)
    continuation = critic_continuation(critic, config)
    overruled = 0
    for life in entry_states(config, critic.rule, 3, seed=7):
        candidates = candidate_plans(life, critic.rule(life), critic.wear)
        masks = np.zeros((len(candidates), config.n_cutters), dtype=bool)
        for row, candidate in zip(masks, candidates, strict=True):
            row[list(candidate.plan.replace)] = True
        futures = sample_futures(config, futures_rng(5, life), 8, 40)
        fast = urgency_rollout_returns(
            life, masks, futures, PARAMS, critic.wear, config, 1.0, continuation,
            critic_entries,
        )
        before = critic.overruled
        slow = np.stack([
            _python_returns(life, c.plan, futures, critic, config, critic_entries, 1.0)
            for c in candidates
        ])
        overruled += critic.overruled - before
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-9)
    # The critic did overrule its rule in these rollouts: the continuation was exercised.
    assert overruled > 0


def test_no_critic_entries_is_the_plain_rule():
    config = SiteConfig(cutterhead_diameter=2.0, cutter_life=60_000)
    critic = _critic_rule(config, seed=0)
    life = entry_states(config, critic.rule, 1, seed=7)[0]
    masks = np.zeros((2, config.n_cutters), dtype=bool)
    masks[:, life <= 0] = True
    masks[1, :3] = True
    futures = sample_futures(config, futures_rng(1, life), 8, 30)
    plain = urgency_rollout_returns(life, masks, futures, PARAMS, critic.wear, config, 2.0)
    zero = urgency_rollout_returns(
        life, masks, futures, PARAMS, critic.wear, config, 2.0, critic_continuation(critic, config),
        0,
    )
    np.testing.assert_array_equal(plain, zero)


def test_the_planner_refuses_a_critic_it_cannot_continue_with():
    config = SiteConfig(cutterhead_diameter=2.0, cutter_life=60_000)
    critic = _critic_rule(config, seed=0)
    with pytest.raises(ValueError, match="needs a critic"):
        RolloutPlanner(critic.rule, config, critic_entries=1)
    other = UrgencyRule(wear=critic.rule.wear, horizon=30.0, urgency=4.0, span_bonus=25.0)
    with pytest.raises(ValueError, match="own rule"):
        RolloutPlanner(other, config, critic=critic, critic_entries=1)
    with pytest.raises(ValueError, match="cannot build"):
        critic_continuation(_critic_rule(config, 0, ("cutter_life", "wear_last_stroke")), config)
    planner = RolloutPlanner(critic.rule, config, futures=8, horizon=20, critic=critic,
                             critic_entries=2)
    assert planner.describe()["critic_entries"] == 2
    life = entry_states(config, critic.rule, 1, seed=7)[0]
    assert planner.decide(life) == planner.decide(life.copy())
