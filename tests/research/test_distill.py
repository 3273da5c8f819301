"""``research.distill``: the rollout policy distilled into a TD3 actor that observes the rule's
plan; tiny, seeded runs."""

from __future__ import annotations

import json

import numpy as np
import torch

from research.agent import Observer
from research.distill import RememberingExpert, collect_parallel, main
from research.improve import RolloutPolicy
from tbmsim.config import SiteConfig
from tbmsim.policies import best_rule

torch.set_num_threads(1)

TINY = [
    *("--demo-episodes", "2", "--dagger-rounds", "1", "--dagger-episodes", "1"),
    *("--futures", "2", "--horizon", "20", "--grad-steps", "20", "--batch-size", "64"),
    *("--val-episodes", "1", "--net-arch", "16"),
]


def test_the_expert_is_asked_once_per_state():
    calls = []

    class Counting:
        name = "counting"

        def __call__(self, life):
            calls.append(1)
            return best_rule()(life)

    expert = RememberingExpert(Counting(), keep=2)
    life = np.ones(41, dtype=np.float32)
    life[40] = 0.0
    assert expert(life) == expert(life) == best_rule()(life)
    assert len(calls) == 1
    for value in (0.5, 0.25, 0.125):  # past ``keep`` answers the memory starts again
        expert(np.full(41, value, dtype=np.float32))
    assert len(calls) == 4


def test_workers_split_the_episodes_not_the_labels():
    config = SiteConfig(strokes_per_episode=120)
    base = best_rule(config=config)
    expert = RememberingExpert(RolloutPolicy(base, config, futures=2, horizon=10))
    observer = Observer(config, ["cutter_life", "rule_plan"], rule=base)
    one, totals_one = collect_parallel(expert, config, [5, 6, 7], observer, workers=1)
    two, totals_two = collect_parallel(expert, config, [5, 6, 7], observer, workers=2)
    np.testing.assert_array_equal(np.sort(totals_one), np.sort(totals_two))
    rows = sorted(map(bytes, np.concatenate([one.obs, one.targets], axis=1).astype(np.float32)))
    rows_two = sorted(map(bytes, np.concatenate([two.obs, two.targets], axis=1).astype(np.float32)))
    assert rows == rows_two and len(one) == 3 * 120


def test_cli_distils_into_a_checkpoint_that_names_its_rule(tmp_path):
    from tbmsim.checkpoint import load_checkpoint

    assert main([*TINY, "--seed", "3", "--out", str(tmp_path / "a")]) == 0
    assert main([*TINY, "--seed", "3", "--out", str(tmp_path / "b")]) == 0
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    rule = best_rule()
    assert summary["feature_rule"] == rule.name
    assert summary["demonstrator"].startswith(f"rollout({rule.name}, K=2, H=20")
    assert summary["features"] == ["cutter_life", "rule_plan", "strokes_left"]
    curve = json.loads((tmp_path / "a" / "curve.json").read_text())
    assert [c["phase"] for c in curve] == ["bc", "dagger"]
    assert curve[0]["validation_minus_rule"] == curve[0]["validation"] - summary["rule_validation"]
    checkpoint = load_checkpoint(tmp_path / "a" / "checkpoint")
    assert checkpoint.model_id == "distill-rollout-3"
    assert checkpoint.feature_rule == rule
    other = load_checkpoint(tmp_path / "b" / "checkpoint")
    assert checkpoint.manifest.weights_sha256 == other.manifest.weights_sha256  # seeded


def test_cli_clones_the_rule_itself_with_expert_rule(tmp_path):
    from tbmsim.checkpoint import load_checkpoint

    assert main([*TINY, "--expert", "rule", "--seed", "1", "--out", str(tmp_path / "r")]) == 0
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["demonstrator"] == summary["feature_rule"] == best_rule().name
    checkpoint = load_checkpoint(tmp_path / "r" / "checkpoint")
    assert checkpoint.model_id == "clone-rule-plan-1"


def test_cli_trains_for_another_setting_with_its_own_rule(tmp_path):
    from tbmsim.checkpoint import load_checkpoint

    settings = tmp_path / "rules.json"
    params = {"horizon": 5.0, "urgency": 2.0, "span_bonus": 3.0}
    settings.write_text(json.dumps({"tuning": {"params": params}}))
    args = [*TINY, "--expert", "rule", "--cutter-life", "40000", "--bearing-check-mode", "code"]
    assert main([*args, "--rule-settings", str(settings), "--out", str(tmp_path / "s")]) == 0
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    assert summary["site_overrides"] == {"cutter_life": 40000.0, "bearing_check_mode": "code"}
    checkpoint = load_checkpoint(tmp_path / "s" / "checkpoint")
    assert checkpoint.site_config.cutter_life == 40000.0
    assert checkpoint.manifest.feature_rule.params == params
    assert checkpoint.feature_rule.name == summary["feature_rule"]
    assert checkpoint.model_id == "clone-rule-plan-life40k-codebearing-0"
