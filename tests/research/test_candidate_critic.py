"""``research.candidate_critic``: a regression of the rollout advantages of the candidate plans,
and the rule acting on it; tiny, seeded runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from research.candidate_critic import CandidateCritic, critic_policy, family_names, main
from tbmsim.config import SiteConfig
from tbmsim.evaluation import evaluate
from tbmsim.policies import best_rule

torch.set_num_threads(1)


def test_a_critic_that_never_clears_the_margin_is_the_rule():
    families = family_names()
    critic = CandidateCritic(3 * 41, len(families))
    config = SiteConfig(strokes_per_episode=300)
    policy = critic_policy(critic, families, margin=1e9)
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
    assert summary["demonstrator"] == f"critic-over-candidates({best_rule().name}, margin=0)"
    assert load_checkpoint(tmp_path / "d" / "checkpoint").model_id == "distill-critic-0"
    assert not (tmp_path / "d" / "checkpoint" / "critic.pt").exists()  # not observed: not saved

    # Shown the critic's plan as a fourth block, the actor's checkpoint carries the critic.
    features = ["cutter_life", "rule_plan", "strokes_left", "critic_plan"]
    assert distill([*tiny, "--features", *features, "--out", str(tmp_path / "p")]) == 0
    checkpoint = load_checkpoint(tmp_path / "p" / "checkpoint")
    assert checkpoint.model_id == "critic-plan-0"
    assert checkpoint.manifest.feature_critic.weights_file == "critic.pt"
    expert = critic_policy(critic, families, margin=0.0)
    rng = np.random.default_rng(4)
    overruled = 0
    for _ in range(60):
        life = rng.random(41) ** 3
        life[rng.integers(30, 41)] = 0.0
        assert checkpoint.feature_critic(life) == expert(life)
        overruled += expert(life) != expert.rule(life)
        block = checkpoint.observe(life)[3 * 41 :]
        np.testing.assert_array_equal(np.flatnonzero(block), expert(life).acted_on)
    assert overruled > 0


def test_the_critic_plan_feature_needs_the_critic_as_expert(tmp_path):
    from research.distill import main as distill

    features = ["cutter_life", "rule_plan", "critic_plan"]
    with pytest.raises(SystemExit, match="critic_plan: needs --expert critic"):
        distill(["--expert", "rule", "--features", *features, "--out", str(tmp_path / "x")])


def test_the_seed_sweep_reports_what_each_seed_scored_held_out(tmp_path):
    from research.distill import main as distill
    from research.experiments.critic_plan_seeds import FEATURES
    from research.experiments.critic_plan_seeds import main as sweep

    # Tiny runs in the sweep's folders: it reads them instead of running its full recipe.
    for seed in (0, 1):
        critic_dir = tmp_path / f"critic-seed-{seed}"
        assert (
            main(
                [
                    *("--episodes", "1", "--futures", "2", "--horizon", "10", "--steps", "20"),
                    *("--val-episodes", "2", "--margins", "0.01", "--seed", str(seed)),
                    *("--out", str(critic_dir)),
                ]
            )
            == 0
        )
        assert (
            distill(
                [
                    *("--expert", "critic", "--critic", str(critic_dir), "--features", *FEATURES),
                    *("--demo-episodes", "1", "--dagger-rounds", "0", "--grad-steps", "10"),
                    *("--batch-size", "64", "--val-episodes", "1", "--net-arch", "16"),
                    *(
                        "--test-episodes",
                        "2",
                        "--seed",
                        str(seed),
                        "--out",
                        str(tmp_path / f"critic-plan-{seed}"),
                    ),
                ]
            )
            == 0
        )
    out = tmp_path / "report.json"
    assert sweep(["--seeds", "0", "1", "--runs-dir", str(tmp_path), "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["of"] == 2 and [r["seed"] for r in report["runs"]] == [0, 1]
    for run in report["runs"]:
        actor = json.loads((tmp_path / f"critic-plan-{run['seed']}" / "summary.json").read_text())
        paired = actor["test"]["paired_agent_minus"]["demonstrator"]
        assert run["held_out_minus_rule"] == paired
        assert run["wall_s"] > run["actor_wall_s"] > 0
    assert report["beat_rule"] == sum(r["held_out_minus_rule"]["mean"] > 0 for r in report["runs"])


def test_a_critic_for_another_setting_is_distilled_only_on_that_setting(tmp_path):
    from research.distill import main as distill
    from tbmsim.checkpoint import load_checkpoint

    settings = ["--cutter-life", "40000", "--rule-settings", "research/results/rules_life40k.json"]
    assert (
        main(
            [
                *("--episodes", "1", "--futures", "2", "--horizon", "10", "--steps", "20"),
                *(
                    "--val-episodes",
                    "2",
                    "--margins",
                    "0.01",
                    *settings,
                    "--out",
                    str(tmp_path / "c"),
                ),
            ]
        )
        == 0
    )
    summary = json.loads((tmp_path / "c" / "summary.json").read_text())
    assert summary["site_overrides"] == {"cutter_life": 40000.0}
    assert summary["rule_params"]["horizon"] == pytest.approx(5.38, abs=0.01)
    tiny = [
        *("--expert", "critic", "--critic", str(tmp_path / "c")),
        *("--features", "cutter_life", "rule_plan", "strokes_left", "critic_plan"),
        *("--demo-episodes", "1", "--dagger-rounds", "0", "--grad-steps", "10"),
        *("--batch-size", "64", "--val-episodes", "1", "--net-arch", "16"),
    ]
    with pytest.raises(SystemExit, match="not over .* pass the same --cutter-life"):
        distill([*tiny, "--out", str(tmp_path / "default-site")])
    with pytest.raises(SystemExit, match="not over"):
        distill([*tiny, "--cutter-life", "40000", "--out", str(tmp_path / "untuned-rule")])
    assert distill([*tiny, *settings, "--out", str(tmp_path / "d")]) == 0
    checkpoint = load_checkpoint(tmp_path / "d" / "checkpoint")
    assert checkpoint.model_id == "critic-plan-life40k-0"
    assert checkpoint.site_config.cutter_life == 40000
    assert checkpoint.feature_critic.rule == checkpoint.feature_rule
    assert checkpoint.feature_rule.horizon == pytest.approx(5.38, abs=0.01)
