"""The behaviour-cloning pieces: the threshold loss, the urgency rule and the training CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch import nn

from research.agent import (
    ACT_LOGIT,
    Demonstrations,
    column_logits,
    decision_targets,
    fit,
    init_zero_detectors,
    threshold_loss,
)
from research.rules import UrgencyRule
from tbmsim.actions import LEAVE, Plan, decode_targets
from tbmsim.config import SiteConfig

torch.set_num_threads(1)


def _toy_actor(n: int, hidden: int = 16) -> nn.Sequential:
    # The layout of an SB3 TD3 actor.mu: Linear, ReLU, Linear, ReLU, Linear, Tanh.
    return nn.Sequential(
        nn.Linear(n, hidden),
        nn.ReLU(),
        nn.Linear(hidden, hidden),
        nn.ReLU(),
        nn.Linear(hidden, n * n),
        nn.Tanh(),
    )


def _toy_data(n: int, rng: np.random.Generator, size: int = 400) -> Demonstrations:
    """Lives in (0, 1]; a third of the states have one cutter at 0, which must be replaced."""
    obs = rng.uniform(0.05, 1.0, size=(size, n)).astype(np.float32)
    broken = rng.integers(0, n, size=size)
    hit = rng.random(size) < 1 / 3
    obs[hit, broken[hit]] = 0.0
    plans = [Plan(tuple(np.flatnonzero(o <= 0).tolist())) for o in obs]
    return Demonstrations(obs, decision_targets(plans, n))


def test_loss_over_chosen_columns_equals_the_full_loss_on_those_columns():
    n = 4
    torch.manual_seed(0)
    logits = torch.randn(3, n * n)
    targets = torch.tensor([[LEAVE, 1, LEAVE, 0], [LEAVE] * 4, [0, LEAVE, LEAVE, LEAVE]])
    full = threshold_loss(logits, targets)
    every = threshold_loss(logits, targets, torch.arange(n * n))
    assert torch.allclose(full, every)
    some = torch.tensor([0, 5, 12, 15])
    assert torch.allclose(
        threshold_loss(logits[:, some], targets, some),
        threshold_loss(logits[:, some], targets, some.expand(3, -1)),
    )


def test_loss_is_lower_on_the_right_side_of_the_threshold():
    n = 3
    targets = torch.tensor([[LEAVE, 1, LEAVE]])
    right = torch.full((1, n * n), -3.0)
    right[0, 1 * n + 1] = ACT_LOGIT + 2.0
    wrong = right.clone()
    wrong[0, 1 * n + 1] = ACT_LOGIT - 0.1  # tanh just below 0.9: the cutter is left in
    assert threshold_loss(right, targets) < threshold_loss(wrong, targets)


def test_fitting_the_toy_rule_crosses_the_decoding_threshold():
    n = 5
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    actor = _toy_actor(n)
    init_zero_detectors(actor, n)
    train, held_out = _toy_data(n, rng), _toy_data(n, rng, size=200)
    fit(actor, train, 400, rng, batch_size=64, learning_rate=3e-3, acting_fraction=0.3)
    with torch.inference_mode():
        actions = actor(torch.as_tensor(held_out.obs)).numpy()
    decoded = np.stack([decode_targets(a, n) for a in actions])
    assert (decoded == held_out.targets).all(axis=1).mean() > 0.95
    acting = (held_out.targets != LEAVE).any(axis=1)
    assert acting.any() and (decoded[acting] == held_out.targets[acting]).all(axis=1).mean() > 0.9


def test_column_logits_match_the_full_forward_pass():
    n = 4
    actor = _toy_actor(n)
    obs = torch.rand(2, n)
    columns = torch.tensor([0, 3, 7, 15])
    assert torch.allclose(
        column_logits(actor, obs, columns), actor[:-1](obs)[:, columns], atol=1e-6
    )


def test_zero_detectors_fire_on_a_broken_cutter_only():
    n = 4
    actor = _toy_actor(n, hidden=8)
    init_zero_detectors(actor, n)
    with torch.no_grad():
        hidden = actor[:2](torch.tensor([[0.0, 0.01, 0.5, 1.0]]))[0, :n]
    assert hidden[0].item() == pytest.approx(1.0) and torch.all(hidden[1:] == 0)


@pytest.fixture(scope="module")
def urgency_rule() -> UrgencyRule:
    return UrgencyRule.for_site(SiteConfig(), horizon=50.0, urgency=6.0, span_bonus=0.0)


def test_urgency_rule_waits_until_a_cutter_is_at_zero(urgency_rule):
    life = np.ones(41)
    life[40] = 0.001
    assert urgency_rule(life).is_empty


def test_urgency_rule_renews_a_broken_cutter_alone_when_nothing_is_urgent(urgency_rule):
    life = np.ones(41)
    life[3] = 0.0
    life[38:] = 0.5  # worn, but about 25+ strokes left at mean wear
    assert urgency_rule(life).replace == (3,)


def test_urgency_rule_bundles_worn_cutters_that_fail_soon(urgency_rule):
    life = np.ones(41)
    life[3] = 0.0
    life[38:] = 0.05  # a few strokes left at mean wear
    assert urgency_rule(life).replace == (3, 38, 39, 40)


def test_cli_writes_a_servable_checkpoint_and_is_reproducible(tmp_path):
    from research.train import main
    from tbmsim.checkpoint import load_checkpoint

    settings = tmp_path / "rules.json"
    settings.write_text(
        json.dumps({"tuning": {"params": {"horizon": 50.0, "urgency": 6.0, "span_bonus": 20.0}}})
    )
    args = [
        "--seed",
        "3",
        "--timesteps",
        "2000",
        "--demo-episodes",
        "1",
        "--dagger-episodes",
        "1",
        "--grad-steps",
        "20",
        "--batch-size",
        "64",
        "--val-episodes",
        "1",
        "--net-arch",
        "16",
        "--rule-settings",
        str(settings),
    ]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    for name in ("model.zip", "curve.json", "summary.json", "checkpoint/policy.pt"):
        assert (tmp_path / "a" / name).is_file()
    curve = json.loads((tmp_path / "a" / "curve.json").read_text())
    assert [p["steps"] for p in curve] == [1000, 2000]
    checkpoint = load_checkpoint(tmp_path / "a" / "checkpoint")
    assert checkpoint.manifest.net_arch == [16]
    action = checkpoint.predict(np.ones(41, dtype=np.float32))
    assert action.shape == (41 * 41,)
    other = load_checkpoint(tmp_path / "b" / "checkpoint")
    assert checkpoint.manifest.weights_sha256 == other.manifest.weights_sha256


def test_cli_refuses_a_bad_budget(tmp_path, capsys):
    from research.train import main

    with pytest.raises(SystemExit) as exc:
        main(["--timesteps", "0", "--out", str(tmp_path)])
    assert exc.value.code != 0
    assert "--timesteps" in capsys.readouterr().err
