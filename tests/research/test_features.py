"""``--features``: the clone trained on cutter_life + cutter_broken + strokes_left, its
observations equal to the service's (``Checkpoint.observe``) and its checkpoint round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from research.agent import Observer, init_zero_detectors
from tbmsim.checkpoint import build_observation, site_mean_wear
from tbmsim.config import SiteConfig

torch.set_num_threads(1)

FEATURES = ["cutter_life", "cutter_broken", "strokes_left"]


def test_the_default_observer_passes_the_lives_through():
    life = np.random.default_rng(0).random((3, 41)).astype(np.float32)
    observer = Observer(SiteConfig())
    assert observer.plain and observer.size == 41 and observer.life_offset() == 0
    np.testing.assert_array_equal(observer(life), life)


def test_the_feature_observer_is_the_checkpoints_observation():
    config = SiteConfig()
    observer = Observer(config, FEATURES)
    life = np.random.default_rng(1).random((2, 41)).astype(np.float32)
    life[0, 5] = 0.0
    expected = build_observation(FEATURES, life, wear=site_mean_wear(config))
    np.testing.assert_array_equal(observer(life), expected)
    assert observer.size == 123 and observer(life).shape == (2, 123)
    with pytest.raises(ValueError, match="at most once"):
        Observer(config, ["cutter_life", "cutter_life"])
    with pytest.raises(ValueError):
        Observer(config, ["wear_last_stroke"])  # needs history the clone's data lacks


def test_zero_detectors_read_the_lives_at_their_offset():
    n = 3
    actor = nn.Sequential(nn.Linear(2 * n, 8), nn.ReLU())
    init_zero_detectors(actor, n, offset=n)
    with torch.no_grad():
        hidden = actor(torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.5, 1.0]]))[0, :n]
    assert hidden[0].item() == pytest.approx(1.0) and torch.all(hidden[1:] == 0)


def test_cli_trains_on_the_features_and_the_checkpoint_round_trips(tmp_path):
    from stable_baselines3 import TD3

    from research.train import main
    from tbmsim.checkpoint import load_checkpoint
    from trainer.evaluate import CheckpointPolicy

    settings = tmp_path / "rules.json"
    settings.write_text(
        json.dumps({"tuning": {"params": {"horizon": 50.0, "urgency": 6.0, "span_bonus": 20.0}}})
    )
    args = [
        *("--seed", "4", "--timesteps", "2000", "--demo-episodes", "1"),
        *("--dagger-episodes", "1", "--grad-steps", "20", "--batch-size", "64"),
        *("--val-episodes", "1", "--net-arch", "16", "--rule-settings", str(settings)),
        *("--features", *FEATURES),
    ]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["features"] == FEATURES
    checkpoint = load_checkpoint(tmp_path / "a" / "checkpoint")
    assert checkpoint.manifest.observation_features == FEATURES
    assert checkpoint.manifest.observation_shape == [123]
    assert checkpoint.model_id == "bc-urgency-features-4"
    other = load_checkpoint(tmp_path / "b" / "checkpoint")
    assert checkpoint.manifest.weights_sha256 == other.manifest.weights_sha256

    model = TD3.load(tmp_path / "a" / "model.zip", device="cpu")
    observer = Observer(checkpoint.site_config, FEATURES)
    policy = CheckpointPolicy(checkpoint)  # what `trainer evaluate` runs
    rng = np.random.default_rng(3)
    for _ in range(10):
        life = rng.random(41).astype(np.float32)
        life[rng.integers(41)] = 0.0
        obs = checkpoint.observe(life)
        np.testing.assert_array_equal(obs, observer(life))
        theirs, _ = model.predict(obs, deterministic=True)
        np.testing.assert_array_equal(policy(life), theirs)

    from research.experiments.clone_errors import CATEGORIES, clone_errors

    errors = clone_errors(tmp_path / "a" / "checkpoint", 1, settings)
    assert errors["features"] == FEATURES and set(errors["cutters_per_episode"]) == set(CATEGORIES)
