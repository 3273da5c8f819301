"""The site recipe's ``teacher: planner`` (issue 19, item 3: distil the rollout planner into the
TD3 actor) and ``train --rule-settings``, on the 5-cutter site with tiny settings."""

from __future__ import annotations

import json

import numpy as np
import pytest
from recipe_support import TINY_RECIPE

from tbmsim.checkpoint import load_checkpoint
from tbmsim.config import SiteConfig
from tbmsim.planner import RolloutPlanner
from tbmsim.policies import make_rule
from trainer import imitation
from trainer.__main__ import main
from trainer.imitation import collect, decision_targets
from trainer.presets import PresetError, apply_overrides, load_preset
from trainer.recipe import actor as actor_stage
from trainer.recipe.actor import (
    PlannerTeacher,
    distil,
    make_agent,
    recipe_observer,
    teacher_for,
)
from trainer.recipe.critic import CandidateFamilies, critic_policy, fit_critic, label_episodes

PLANNER = ["teacher=planner", "planner_futures=8", "workers=1"]


@pytest.fixture(scope="module")
def planner_preset():
    return apply_overrides(load_preset("critic-plan")[1], TINY_RECIPE + PLANNER)


@pytest.fixture(scope="module")
def fast_site() -> SiteConfig:
    # The 5-cutter site with cutters that wear out within a 40-stroke episode: its entries
    # have several candidate plans, where the planner and the critic can differ from the rule
    # (on the 400,000 m site they are blocky breaks of new cutters, with one candidate).
    return SiteConfig(cutterhead_diameter=1.0, strokes_per_episode=40, cutter_life=2000)


@pytest.fixture(scope="module")
def rule(fast_site):
    return make_rule("urgency", fast_site, horizon=10.0, urgency=4.0, span_bonus=5.0)


@pytest.fixture(scope="module")
def critic(fast_site, planner_preset, rule):
    families = CandidateFamilies.for_site(planner_preset, fast_site)
    labels = label_episodes(fast_site, rule, families, planner_preset, [7_000_000, 7_000_001],
                            seed=0)
    return critic_policy(fit_critic(labels, families.names, 30, 0, 8), families, 0.0, rule)


def test_the_teacher_option_is_validated():
    preset = load_preset("critic-plan")[1]
    assert preset.teacher == "critic" and preset.planner_futures == 512
    planner = apply_overrides(preset, ["teacher=planner", "planner_futures=64"])
    assert planner.teacher == "planner" and planner.planner_futures == 64
    with pytest.raises(PresetError, match="teacher: Input should be 'critic' or 'planner'"):
        apply_overrides(preset, ["teacher=oracle"])
    with pytest.raises(PresetError, match="planner_futures: Input should be greater than"):
        apply_overrides(preset, ["teacher=planner", "planner_futures=1"])


def test_teacher_for_builds_the_served_planner(fast_site, planner_preset, rule, critic):
    assert teacher_for(planner_preset.model_copy(update={"teacher": "critic"}), fast_site,
                       rule, critic) is critic
    teacher = teacher_for(planner_preset, fast_site, rule, critic)
    assert isinstance(teacher, PlannerTeacher) and teacher.elsewhere is critic
    served = RolloutPlanner(rule, fast_site, narrow_span=False)
    # The service's settings (tbmsim.planner's defaults: ground on), but planner_futures and
    # no span narrowing (the distillation runs were made before it).
    assert teacher.planner.describe() == {**served.describe(), "futures": 8}
    assert teacher.planner.ground and not teacher.planner.narrow_span
    blind = teacher_for(planner_preset.model_copy(update={"planner_ground": False}), fast_site,
                        rule, critic)
    assert blind.planner.describe() == {**served.describe(), "futures": 8, "ground": False}


def test_the_planner_labels_each_entry_with_the_stroke_before(fast_site, rule):
    """Teacher-driven: every state is labelled with the planner's plan for it and the life one
    stroke before in the same episode (None at its first stroke), elsewhere with the rule's."""
    planner = RolloutPlanner(rule, fast_site, futures=8, horizon=10, margin_se=0.0,
                             horizons=(2, 5, 10), span_horizons=(10,))
    teacher = PlannerTeacher(planner, rule)
    seeds = [3, 4]
    data, totals = collect(teacher, fast_site, seeds)
    n, k = fast_site.n_cutters, len(seeds)
    lives = data.obs.reshape(fast_site.strokes_per_episode, k, n)
    targets = data.targets.reshape(fast_site.strokes_per_episode, k, n)
    entries = overruled = ground_matters = 0
    for stroke in range(fast_site.strokes_per_episode):
        for episode in range(k):
            life = lives[stroke, episode]
            previous = None if stroke == 0 else lives[stroke - 1, episode]
            decision = planner.decide(life, previous=previous)
            plan = rule(life) if decision is None else decision.plan
            np.testing.assert_array_equal(targets[stroke, episode],
                                          decision_targets([plan], n)[0])
            if decision is not None:
                entries += 1
                overruled += plan != rule(life)
                ground_matters += plan != planner.decide(life).plan
    # Labels the rule (or a planner blind to the stroke before) would give fail the test.
    assert entries > 0 and overruled > 0 and ground_matters > 0
    # The teacher drove: its episodes' rewards are those of the planner as a policy.
    again, _ = collect(teacher, fast_site, seeds)
    np.testing.assert_array_equal(again.targets, data.targets)
    assert np.all(np.isfinite(totals))


def test_distil_fits_the_actor_on_the_planners_labels(fast_site, planner_preset, rule,
                                                       critic, monkeypatch):
    teacher = teacher_for(planner_preset, fast_site, rule, critic)
    observer = recipe_observer(fast_site, rule, critic)
    model = make_agent(fast_site, planner_preset, observer, 0)
    fitted = []
    real_fit = actor_stage.fit

    def recording_fit(actor_mu, data, *args, **kwargs):
        fitted.append(data)
        return real_fit(actor_mu, data, *args, **kwargs)

    monkeypatch.setattr(actor_stage, "fit", recording_fit)
    first = 0
    distil(model, teacher, observer, fast_site, planner_preset, seed=0, first_seed=first,
           validation_seeds=[1_000_000], rule_validation=0.0)
    demo_seeds = list(range(first, first + planner_preset.demo_episodes))
    planner_demos, _ = collect(teacher, fast_site, demo_seeds, observe=observer)
    critic_demos, _ = collect(critic, fast_site, demo_seeds, observe=observer)
    behaviour_cloning = fitted[0]
    np.testing.assert_array_equal(behaviour_cloning.obs, planner_demos.obs)
    np.testing.assert_array_equal(behaviour_cloning.targets, planner_demos.targets)
    # The critic's own labels are not what the actor was fitted on.
    assert not np.array_equal(planner_demos.targets, critic_demos.targets)
    assert len(fitted) == 1 + planner_preset.dagger_rounds
    assert len(fitted[-1]) > len(behaviour_cloning)


def _args(site_file, out, model_id, *extra):
    sets = [arg for pair in (("--set", s) for s in TINY_RECIPE + PLANNER) for arg in pair]
    return ["train", "--site", site_file, *sets, "--test-episodes", "3", "--out", str(out),
            "--model-id", model_id, "--quiet", *extra]


def test_a_planner_taught_model_is_remade_from_its_rules(small_site_file, tmp_path):
    """The same seed gives the same model, and a run that reads the rules the first one tuned
    (``--rule-settings``) gives it too."""
    assert main(_args(small_site_file, tmp_path, "tuned")) == 0
    rules = tmp_path / "tuned" / "rule_settings.yaml"
    assert main(_args(small_site_file, tmp_path, "read", "--rule-settings", str(rules))) == 0
    tuned = load_checkpoint(tmp_path / "tuned").manifest
    read = load_checkpoint(tmp_path / "read").manifest
    assert tuned.recipe["teacher"] == "planner" and tuned.recipe["planner_futures"] == 8
    assert "rollout planner" in tuned.preset["description"]
    summary = json.loads(
        (tmp_path / "tuned" / "stages" / "3-actor" / "seed-0" / "summary.json").read_text()
    )
    assert summary["teacher"] == "planner" and summary["teacher_name"].startswith("rollout(")
    assert read.site_rules.model_dump() == tuned.site_rules.model_dump()
    assert read.weights_sha256 == tuned.weights_sha256
    assert read.evaluation.paired_difference.per_seed == tuned.evaluation.paired_difference.per_seed
    assert read.command[-2:] == ["--rule-settings", str(rules)]


def test_rule_settings_that_do_not_fit_are_refused(small_site_file, tmp_path, capsys):
    other = tmp_path / "other.yaml"
    other.write_text(
        "training_seeds: {first: 0, episodes: 30}\nsite_config_is_default: false\nbest: urgency\n"
        "rules: {}\n"
    )
    assert main(_args(small_site_file, tmp_path, "bad", "--rule-settings", str(other))) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rule-settings" in err[0] and "every rule kind" in err[0]
    assert not (tmp_path / "bad").exists()
    assert main(["train", "--preset", "cpu-td3", "--rule-settings", str(other), "--out",
                 str(tmp_path)]) == 2
    assert "applies to the site recipe only" in capsys.readouterr().err


def test_only_the_planner_reads_the_stroke_before(fast_site, rule):
    """A demonstrator without ``reads_previous`` is asked with the state alone (the rules and
    the critic's policy keep their one-argument call)."""
    seen = []

    def plain(life):
        seen.append(life)
        return rule(life)

    assert imitation._label(plain, np.ones(fast_site.n_cutters), np.zeros(5)) == rule(
        np.ones(fast_site.n_cutters)
    )
    assert len(seen) == 1
