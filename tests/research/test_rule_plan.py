"""``--features cutter_life rule_plan``: the clone sees where its demonstrator acts; the
checkpoint names that rule (``feature_rule``) so the service rebuilds the same observation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from research.agent import Observer
from research.rules import UrgencyRule
from tbmsim.config import SiteConfig

torch.set_num_threads(1)

FEATURES = ["cutter_life", "rule_plan"]
PARAMS = {"horizon": 50.0, "urgency": 6.0, "span_bonus": 20.0}


def test_the_observer_needs_the_rule_for_rule_plan():
    config = SiteConfig()
    with pytest.raises(ValueError, match="rule_plan needs the rule"):
        Observer(config, FEATURES)
    observer = Observer(config, FEATURES, rule=UrgencyRule.for_site(config, **PARAMS))
    life = np.ones(41)
    life[40] = 0.0
    assert observer.size == 82 and observer(life)[81] == 1.0 and observer(life)[41:81].sum() == 0
    assert Observer(config, ["cutter_life"], rule=observer.rule).rule is None  # unused: dropped


def test_cli_saves_the_feature_rule_and_the_service_observes_the_same(tmp_path):
    from stable_baselines3 import TD3

    from research.train import main
    from tbmsim.checkpoint import load_checkpoint
    from trainer.evaluate import CheckpointPolicy

    settings = tmp_path / "rules.json"
    settings.write_text(json.dumps({"tuning": {"params": PARAMS}}))
    args = [
        *("--seed", "4", "--timesteps", "2000", "--demo-episodes", "1"),
        *("--dagger-episodes", "1", "--grad-steps", "20", "--batch-size", "64"),
        *("--val-episodes", "1", "--net-arch", "16", "--rule-settings", str(settings)),
        *("--features", *FEATURES, "--out", str(tmp_path / "a")),
    ]
    assert main(args) == 0
    checkpoint = load_checkpoint(tmp_path / "a" / "checkpoint")
    assert checkpoint.manifest.observation_features == FEATURES
    assert checkpoint.manifest.feature_rule.model_dump() == {"kind": "urgency", "params": PARAMS}
    demonstrator = UrgencyRule.for_site(checkpoint.site_config, **PARAMS)
    assert checkpoint.feature_rule == demonstrator
    model = TD3.load(tmp_path / "a" / "model.zip", device="cpu")
    observer = Observer(checkpoint.site_config, FEATURES, rule=demonstrator)
    policy = CheckpointPolicy(checkpoint)  # what `trainer evaluate` runs
    rng = np.random.default_rng(3)
    for _ in range(10):
        life = rng.random(41)
        life[rng.integers(41)] = 0.0
        obs = checkpoint.observe(life)
        np.testing.assert_array_equal(obs, observer(life))
        theirs, _ = model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(policy(life), theirs)
