"""The site recipe of ``python -m trainer train`` (trainer/recipe/), each stage on a 5-cutter
site with tiny settings: a few episodes, futures and gradient steps."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml
from recipe_support import TINY_RECIPE

from tbmsim.actions import Plan, encode, encode_targets
from tbmsim.checkpoint import load_checkpoint
from tbmsim.config import SiteConfig
from tbmsim.evaluation import evaluate
from tbmsim.policies import make_rule
from trainer.__main__ import main
from trainer.presets import PresetError, apply_overrides, load_preset
from trainer.recipe.critic import (
    CRITIC_FEATURES,
    CandidateFamilies,
    critic_policy,
    fit_critic,
    label_episodes,
)
from trainer.recipe.preset import RecipePreset
from trainer.recipe.run import StageClock


def _tiny_args(site_file: str, out, model_id: str, *extra: str) -> list[str]:
    sets = [arg for pair in (("--set", s) for s in TINY_RECIPE) for arg in pair]
    return ["train", "--site", site_file, *sets, "--test-episodes", "3", "--out", str(out),
            "--model-id", model_id, "--quiet", *extra]


@pytest.fixture(scope="module")
def tiny_preset() -> RecipePreset:
    return apply_overrides(load_preset("critic-plan")[1], TINY_RECIPE)


@pytest.fixture(scope="module")
def recipe_model(tmp_path_factory, small_site_file):
    out = tmp_path_factory.mktemp("recipe")
    assert main(_tiny_args(small_site_file, out, "tiny-recipe")) == 0
    return out / "tiny-recipe"


def test_the_recipe_is_the_default_preset_and_validated():
    name, preset = load_preset("critic-plan")
    assert name == "critic-plan" and isinstance(preset, RecipePreset)
    assert apply_overrides(preset, ["futures=8", "margins=[0.0, 0.5]"]).futures == 8
    with pytest.raises(PresetError, match="futures: Input should be greater than or equal to 1"):
        apply_overrides(preset, ["futures=0"])
    with pytest.raises(PresetError, match="--set timesteps: unknown preset field"):
        apply_overrides(preset, ["timesteps=10"])
    with pytest.raises(PresetError, match="margins: margins must be at least 0"):
        apply_overrides(preset, ["margins=[-1]"])


def test_train_without_preset_runs_the_recipe_and_refuses_sb3_options(capsys, small_site_file,
                                                                    tmp_path):
    assert main(["train", "--site", small_site_file, "--timesteps", "100", "--out",
                 str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "--timesteps: applies to Stable-Baselines3 presets only" in err[0]
    assert not any(tmp_path.iterdir())


def test_rules_stage_tunes_the_site_and_the_model_carries_them(recipe_model, small_site):
    manifest = load_checkpoint(recipe_model).manifest
    written = yaml.safe_load((recipe_model / "rule_settings.yaml").read_text())
    assert manifest.site_rules is not None
    assert manifest.site_rules.best == written["best"]
    assert set(manifest.site_rules.rules) == set(written["rules"])
    assert manifest.feature_rule.kind == "urgency"
    tuned = written["rules"]["urgency"]["params"]
    assert manifest.feature_rule.params == pytest.approx(tuned)
    assert manifest.evaluation.best_rule == make_rule(
        written["best"], small_site, **written["rules"][written["best"]]["params"]
    ).name
    assert (recipe_model / "stages" / "1-rules" / "rule_settings.yaml").is_file()


def test_critic_stage_labels_entries_and_fits(small_site, tiny_preset):
    rule = make_rule("urgency", small_site, horizon=50.0, urgency=4.0, span_bonus=25.0)
    families = CandidateFamilies.for_site(tiny_preset, small_site)
    seeds = [7_000_000, 7_000_001, 7_000_002]
    one = label_episodes(small_site, rule, families,
                         tiny_preset.model_copy(update={"workers": 1}), seeds, seed=0)
    two = label_episodes(small_site, rule, families, tiny_preset, seeds, seed=0)
    assert one.entries > 0 and len(one) >= one.entries and one.episodes == 3
    # The labels do not depend on how the episodes are split between processes.
    np.testing.assert_array_equal(one.advantage, two.advantage)
    np.testing.assert_array_equal(one.features, two.features)
    assert one.features.shape[1] == len(CRITIC_FEATURES) * small_site.n_cutters
    untrained = fit_critic(one, families.names, 0, 0, 8)
    trained = fit_critic(one, families.names, 300, 0, 8)

    def error(network) -> float:
        with torch.no_grad():
            predicted = network(torch.as_tensor(one.features[one.state]))
        chosen = predicted.gather(1, torch.as_tensor(one.family)[:, None])[:, 0].numpy()
        return float(np.mean((chosen - one.advantage) ** 2))

    assert error(trained) < error(untrained)
    policy = critic_policy(trained, families, 0.0, rule)
    assert evaluate(policy, small_site, 2, 1_000_000).reward.mean == pytest.approx(
        evaluate(policy, small_site, 2, 1_000_000).reward.mean
    )


def test_candidate_horizons_follow_the_site_wear(tiny_preset):
    default = CandidateFamilies.for_site(tiny_preset, SiteConfig())
    assert default.horizons == (25.0, 50.0, 100.0, 200.0)
    fast = CandidateFamilies.for_site(tiny_preset, SiteConfig(cutter_life=40_000))
    # Ten times the wear: horizons a tenth as long.
    assert fast.horizons == pytest.approx((2.5, 5.0, 10.0, 20.0), rel=0.05)
    fixed = CandidateFamilies.for_site(
        tiny_preset.model_copy(update={"scale_horizons": False}), SiteConfig(cutter_life=40_000)
    )
    assert fixed.horizons == default.horizons


def test_actor_and_values_stages_keep_their_output(recipe_model):
    stages = recipe_model / "stages"
    curve = json.loads((stages / "3-actor" / "seed-0" / "curve.json").read_text())
    assert [row["phase"] for row in curve] == ["bc", "dagger"]
    critic = json.loads((stages / "2-critic" / "seed-0" / "summary.json").read_text())
    assert critic["labelled_episodes"] == 3 and critic["margin"] == 0.0
    values = json.loads((stages / "4-values" / "summary.json").read_text())
    assert values["trained"] and values["value_margin"] in (0.0, 1.0e9)
    assert len(values["losses"]) == 1
    evaluation = json.loads((stages / "5-evaluate" / "evaluation.json").read_text())
    assert evaluation["evaluation"]["episodes"] == 3


def test_recipe_checkpoint_serves_values_and_records_its_stages(recipe_model, small_site):
    checkpoint = load_checkpoint(recipe_model)
    manifest = checkpoint.manifest
    assert manifest.critic_trained and manifest.value_margin is not None
    assert manifest.observation_features == [
        "cutter_life", "rule_plan", "strokes_left", "critic_plan",
    ]
    assert set(manifest.stage_seconds) == {"rules", "critic", "actor", "values", "evaluate"}
    assert all(seconds >= 0 for seconds in manifest.stage_seconds.values())
    assert manifest.recipe["recipe"] == "critic-plan" and manifest.recipe["futures"] == 4
    assert manifest.command[:4] == ["python", "-m", "trainer", "train"]
    assert manifest.value_calibration.all_states.states > 0
    life = np.full(small_site.n_cutters, 0.5)
    life[2] = 0.0
    observation = checkpoint.observe(life)
    values = [checkpoint.q_value(observation, encode(plan, small_site.n_cutters))
              for plan in (Plan(), Plan((2,)))]
    assert all(value is not None and np.isfinite(value) for value in values)
    assert values[0] != values[1]


def test_seeds_and_an_exhausted_budget_keep_the_best_so_far(small_site_file, tmp_path,
                                                           monkeypatch):
    """--seeds 2 with the time used up at once: every loop stops after its first unit (one
    labelled episode, the behaviour-cloning round, one chunk of critic steps) and the run
    still ends with an evaluated model of the better seed."""
    monkeypatch.setattr(StageClock, "out_of_time", lambda self: True)
    args = _tiny_args(small_site_file, tmp_path, "two", "--seeds", "2", "--max-minutes", "1")
    assert main(args) == 0
    manifest = load_checkpoint(tmp_path / "two").manifest
    agents = manifest.validation.agents
    assert [agent.seed for agent in agents] == [0, 1]
    kept = max(agents, key=lambda agent: agent.best_validation_reward).seed
    assert manifest.validation.kept_seed == kept
    stages = tmp_path / "two" / "stages"
    for seed in (0, 1):
        curve = json.loads((stages / "3-actor" / f"seed-{seed}" / "curve.json").read_text())
        assert [row["phase"] for row in curve] == ["bc"]
        critic = json.loads((stages / "2-critic" / f"seed-{seed}" / "summary.json").read_text())
        assert critic["labelled_episodes"] == 1
    assert manifest.evaluation.episodes == 3


def test_stage_clock_shares_the_time_left():
    clock = StageClock(max_seconds=100.0)
    clock.begin("rules", 0.25, 1.0)
    assert not clock.out_of_time()
    assert 25.0 <= clock._deadline - clock.start < 25.5
    clock.end()
    clock.begin("critic", 1.0, 4.0)
    assert 25.0 <= clock._deadline - clock.start < 26.0
    assert StageClock(max_seconds=None).out_of_time() is False
    spent = StageClock(max_seconds=0.0)
    spent.begin("rules", 1.0, 1.0)
    assert spent.out_of_time()
    assert set(clock.seconds) == {"rules"}


def test_encode_targets_is_the_codec(small_site):
    n = small_site.n_cutters
    plans = [Plan(), Plan((0, 4)), Plan.build(replace=[1], moves=[(3, 2)])]
    targets = np.stack([plan.to_targets(n) for plan in plans])
    np.testing.assert_array_equal(encode_targets(targets),
                                  np.stack([encode(plan, n) for plan in plans]))
