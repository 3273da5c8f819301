"""``research.candidate_critic``: a regression of the rollout advantages of the candidate plans,
and the rule acting on it; tiny, seeded runs."""

from __future__ import annotations

import json

import torch

from research.candidate_critic import CandidateCritic, CriticPolicy, family_names, main
from tbmsim.config import SiteConfig
from tbmsim.evaluation import evaluate
from tbmsim.policies import best_rule

torch.set_num_threads(1)


def test_a_critic_that_never_clears_the_margin_is_the_rule():
    families = family_names()
    critic = CandidateCritic(3 * 41, len(families))
    config = SiteConfig(strokes_per_episode=300)
    policy = CriticPolicy(critic, families, margin=1e9)
    ours = evaluate(policy, config, 2, 7)
    rule = evaluate(best_rule(), config, 2, 7)  # the policy's rule: the default site's
    assert ours.episode_reward == rule.episode_reward and policy.overruled == 0


def test_cli_labels_fits_and_reports_each_margin(tmp_path):
    args = [
        *("--episodes", "2", "--futures", "2", "--horizon", "10", "--steps", "20"),
        *("--val-episodes", "2", "--margins", "0", "1000", "--out", str(tmp_path / "c")),
    ]
    assert main(args) == 0
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert summary["labelled_candidates"] > 0
    assert set(summary["by_margin"]) == {"0", "1000"}
    assert summary["by_margin"]["1000"]["overruled_per_episode"] == 0
    assert summary["by_margin"]["1000"]["minus_rule"]["mean"] == 0.0


def test_a_saved_critic_loads_and_is_distilled_into_an_actor(tmp_path):
    from research.candidate_critic import load_critic
    from research.distill import main as distill
    from tbmsim.checkpoint import load_checkpoint

    args = [
        *("--episodes", "2", "--futures", "2", "--horizon", "10", "--steps", "20"),
        *("--val-episodes", "2", "--margins", "0", "--out", str(tmp_path / "c")),
    ]
    assert main(args) == 0
    critic, families = load_critic(tmp_path / "c")
    assert families == family_names()
    tiny = [
        *("--expert", "critic", "--critic", str(tmp_path / "c"), "--critic-margin", "0"),
        *("--demo-episodes", "1", "--dagger-rounds", "0", "--grad-steps", "10"),
        *("--batch-size", "64", "--val-episodes", "1", "--net-arch", "16"),
    ]
    assert distill([*tiny, "--out", str(tmp_path / "d")]) == 0
    summary = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert summary["demonstrator"] == "critic-over-candidates(margin=0)"
    assert load_checkpoint(tmp_path / "d" / "checkpoint").model_id == "distill-critic-0"
