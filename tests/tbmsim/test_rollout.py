"""tbmsim.rollout: batched futures and the compiled urgency-rule rollout, checked against the
per-future Python rollout of research.improve on the same futures."""

from __future__ import annotations

import numpy as np
import pytest
from entry_support import entry_states

from research.improve import Futures as PythonFutures
from research.improve import rollout_returns
from tbmsim.candidates import candidate_plans
from tbmsim.config import SiteConfig
from tbmsim.geology import generate_geology
from tbmsim.policies import UrgencyRule, mean_wear_per_stroke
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
