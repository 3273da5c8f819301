"""TD3+BC fine-tuning: replay data with candidate-plan exploration, the update, and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from research.agent import make_td3, td3_preset
from research.finetune import _minibatch, collect_transitions, main, td3_bc_update
from tbmsim.config import SiteConfig
from tbmsim.policies import UrgencyRule

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def short_site() -> SiteConfig:
    return SiteConfig().with_overrides(strokes_per_episode=120)


@pytest.fixture(scope="module")
def rule() -> UrgencyRule:
    return UrgencyRule(horizon=50.0, urgency=4.0, span_bonus=25.0)


def test_exploration_replaces_entry_actions_by_encoded_candidates(short_site, rule):
    model = make_td3(short_site, td3_preset([16]), seed=0)
    rng = np.random.default_rng(0)
    data, totals = collect_transitions(model.actor.mu, rule, short_site, [1, 2], rng, 1.0)
    assert len(data) == 240 and data.action.shape == (240, 41 * 41)
    assert data.reward.sum() == pytest.approx(totals.sum(), rel=1e-6)
    # Life 0 shows up within 120 strokes (the outer cutter wears out in about 53).
    entries = data.entry & (data.obs.min(axis=1) <= 0)
    assert entries.any()
    assert np.all(np.isin(data.action[entries], [-1.0, 1.0]))
    # The next observation of one stroke is the observation of the next (lockstep episodes).
    assert np.array_equal(data.next_obs[:-2], data.obs[2:])


def test_td3_bc_update_fits_the_critic_and_keeps_the_actor_near_the_rule(short_site, rule):
    model = make_td3(short_site, td3_preset([32]), seed=0)
    rng = np.random.default_rng(1)
    data, _ = collect_transitions(model.actor.mu, rule, short_site, [3], rng, 1.0)
    batch = _minibatch(data, rng, 64, 0.25)
    generator = torch.Generator().manual_seed(0)
    first = td3_bc_update(model, batch, generator, update_actor=True, q_weight=0.5)
    for _ in range(60):
        last = td3_bc_update(model, batch, generator, update_actor=True, q_weight=0.5)
    assert last["critic_loss"] < first["critic_loss"]
    assert last["bc_loss"] < first["bc_loss"]
    assert "q" in last


def test_cli_fine_tunes_a_clone_reproducibly(tmp_path):
    from research.train import main as train

    settings = tmp_path / "rules.json"
    settings.write_text(
        json.dumps({"tuning": {"params": {"horizon": 50.0, "urgency": 4.0, "span_bonus": 25.0}}})
    )
    train(
        [
            "--seed",
            "1",
            "--timesteps",
            "1000",
            "--demo-episodes",
            "1",
            "--grad-steps",
            "10",
            "--batch-size",
            "64",
            "--val-episodes",
            "1",
            "--net-arch",
            "16",
            "--rule-settings",
            str(settings),
            "--out",
            str(tmp_path / "clone"),
        ]
    )
    argv = [
        "--checkpoint",
        str(tmp_path / "clone" / "checkpoint"),
        "--prefill-episodes",
        "1",
        "--episodes-per-round",
        "1",
        "--critic-pretrain-steps",
        "5",
        "--steps-per-round",
        "4",
        "--max-rounds",
        "1",
        "--val-episodes",
        "2",
        "--batch-size",
        "32",
    ]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    a = json.loads((tmp_path / "a" / "summary.json").read_text())
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert a["rounds"] == 1 and a["transitions"] == 2000
    assert a["validation_after"] == b["validation_after"]
    assert a["tuned_minus_rule"]["n"] == 2
    assert (tmp_path / "a" / "model.zip").is_file()


def test_cli_fine_tunes_a_feature_clone_through_its_own_observation(tmp_path):
    from research.distill import main as distill

    tiny = [
        *("--expert", "rule", "--demo-episodes", "1", "--dagger-rounds", "0"),
        *("--grad-steps", "10", "--batch-size", "64", "--val-episodes", "1", "--net-arch", "16"),
    ]
    assert distill([*tiny, "--out", str(tmp_path / "clone")]) == 0
    argv = [
        *("--checkpoint", str(tmp_path / "clone" / "checkpoint"), "--prefill-episodes", "1"),
        *("--episodes-per-round", "1", "--critic-pretrain-steps", "5", "--steps-per-round", "4"),
        *("--max-rounds", "1", "--val-episodes", "2", "--batch-size", "32"),
        *("--out", str(tmp_path / "tuned")),
    ]
    assert main(argv) == 0
    summary = json.loads((tmp_path / "tuned" / "summary.json").read_text())
    assert summary["rounds"] == 1 and summary["transitions"] == 2000
    assert summary["tuned_minus_rule"]["n"] == 2
