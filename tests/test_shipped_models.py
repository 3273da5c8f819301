"""The checkpoints in ``models/`` load as the service loads them, each was made by ``python -m
trainer train``, and each site model carries the held-out comparison against its own site's
tuned best rule that the service and the page quote."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tbmsim.actions import decode
from tbmsim.checkpoint import scan_models
from tbmsim.policies import best_rule

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_every_shipped_checkpoint_loads():
    loaded, errors = scan_models(MODELS)
    assert errors == {}
    assert set(loaded) == {p.parent.name for p in MODELS.glob("*/manifest.json")}


def test_every_shipped_model_is_made_by_the_trainer():
    loaded, _ = scan_models(MODELS)
    for model_id, checkpoint in loaded.items():
        manifest = checkpoint.manifest
        assert manifest.command[:4] == ["python", "-m", "trainer", "train"], model_id
        assert "research" not in " ".join(manifest.command), model_id
        assert (MODELS / model_id / "command.txt").read_text().split()[:4] == manifest.command[:4]


def test_each_recipe_model_beats_its_own_sites_rule():
    """The site recipe's models: measured against the best rule tuned for their own site, on
    100 held-out seeds, paired, with the 95% interval above 0; the critic for the actor is
    trained, so the service answers with values."""
    loaded, _ = scan_models(MODELS)
    recipe_models = {k: c for k, c in loaded.items() if c.manifest.recipe is not None}
    assert "critic-plan-0" in recipe_models and len(recipe_models) >= 4
    for model_id, checkpoint in recipe_models.items():
        manifest = checkpoint.manifest
        paired = manifest.evaluation.paired_difference
        assert paired.versus == checkpoint.baseline_rule.name, model_id
        assert paired.n == 100 and paired.ci95_low > 0, (model_id, paired)
        assert manifest.critic_trained and manifest.value_margin is not None, model_id
        assert set(manifest.stage_seconds) == {"rules", "critic", "actor", "values", "evaluate"}
        limit = 45 if checkpoint.n_cutters > 60 else 30
        assert sum(manifest.stage_seconds.values()) / 60 <= limit, model_id


def test_the_default_is_evaluated_against_its_sites_best_rule():
    loaded, _ = scan_models(MODELS)
    default = (MODELS / "DEFAULT").read_text(encoding="utf-8").strip()
    assert default in loaded
    checkpoint = loaded[default]
    paired = checkpoint.manifest.evaluation.paired_difference
    rule = checkpoint.baseline_rule or best_rule(config=checkpoint.site_config)
    assert paired.versus == rule.name and paired.n >= 100
    # It answers a request the way the service asks it: observe, predict, decode.
    life = np.ones(checkpoint.n_cutters)
    life[-1] = 0.0
    plan = decode(checkpoint.predict(checkpoint.observe(life)), checkpoint.n_cutters)
    assert checkpoint.n_cutters - 1 in plan.replace  # the broken outer cutter is renewed
    assert decode(checkpoint.predict(checkpoint.observe(np.ones(checkpoint.n_cutters)))).is_empty


def _state_where_the_critic_overrules(checkpoint) -> np.ndarray:
    """The first entry state of a rule-driven episode where the default's critic picks another
    plan than its rule, and the actor carries out the critic's plan."""
    from tbmsim.env import CutterChangingEnv

    critic = checkpoint.feature_critic
    env = CutterChangingEnv(config=checkpoint.site_config)
    life, _ = env.reset(seed=1_000_000)
    for _ in range(checkpoint.site_config.strokes_per_episode):
        state = np.asarray(life, dtype=np.float64)
        if critic(state) != critic.rule(state):
            return state
        life, *_ = env.step_plan(critic.rule(state))
    raise AssertionError("the critic never overruled its rule on a validation episode")


def test_the_service_advises_the_default_where_it_overrules_the_rule(tmp_path):
    from service_fixtures import app_clients

    loaded, _ = scan_models(MODELS)
    default = (MODELS / "DEFAULT").read_text(encoding="utf-8").strip()
    checkpoint = loaded[default]
    if checkpoint.manifest.feature_critic is None:
        return  # a default without a critic has no such state
    paired = checkpoint.manifest.evaluation.paired_difference
    assert paired.ci95_low > 0  # shipped with a critic only because it beat the rule
    life = _state_where_the_critic_overrules(checkpoint)
    model_plan = decode(checkpoint.predict(checkpoint.observe(life)), checkpoint.n_cutters)
    assert model_plan == checkpoint.feature_critic(life)
    with app_clients(MODELS, f"sqlite:///{tmp_path / 'service.db'}") as start:
        body = start().post("/recommend", json={"cutter_life": life.tolist()}).json()
    assert body["model"]["id"] == default
    assert body["replace"] == list(model_plan.replace)
    assert body["baseline"]["replace"] == list(checkpoint.feature_rule(life).replace)
    assert body["replace"] != body["baseline"]["replace"]
    # Its critic's values decide, by the margin chosen on validation seeds.
    values = body["values"]
    assert values["value_margin"] == checkpoint.manifest.value_margin
    lead = values["baseline"] - values["model"]
    assert body["recommended_source"] == ("baseline" if lead > values["value_margin"] else "model")


def test_the_advisor_asks_the_default_rule_once_per_request(monkeypatch):
    """The default observes the advisor's own rule (rule_plan, critic_plan): one plan of that
    rule serves the observation and the baseline, and the advice is the one computed with the
    rule asked separately for each."""
    from app.services.advisor import Advisor
    from tbmsim.policies import UrgencyRule

    loaded, _ = scan_models(MODELS)
    checkpoint = loaded["critic-plan-0"]
    advisor = Advisor()
    assert advisor.shares_rule(checkpoint)
    rng = np.random.default_rng(5)
    lives = rng.random((60, checkpoint.n_cutters))
    lives[lives < 0.05] = 0.0
    lives[:20, -1] = 0.0  # entries, where the critic is asked too
    lives[20:30] = np.maximum(lives[20:30], 0.2)  # no entry
    calls = []
    rule_call = UrgencyRule.__call__

    def counted(self, observation):
        calls.append(1)
        return rule_call(self, observation)

    monkeypatch.setattr(UrgencyRule, "__call__", counted)
    shared = []
    for life in lives:
        calls.clear()
        shared.append(advisor.advise(checkpoint, life, [], None))
        assert len(calls) == 1
    monkeypatch.setattr(advisor, "shares_rule", lambda _checkpoint: False)
    for life, ours in zip(lives, shared, strict=True):
        theirs = advisor.advise(checkpoint, life, [], None)
        assert ours.model_plan.plan == theirs.model_plan.plan
        assert ours.baseline.plan == theirs.baseline.plan
        assert ours.recommended_source == theirs.recommended_source
        assert ours.warnings == theirs.warnings
        assert ours.model_plan.reward == theirs.model_plan.reward


def test_the_planner_is_measured_with_every_shipped_model_as_the_service_serves_it():
    """Each shipped model's planner_evaluation.json measured the planner the service builds for
    it now (same weights, site, rule and settings), on 100 held-out seeds: a change of the
    planner's defaults without measuring again fails here, not silently in the service."""
    from app.services.advisor import Advisor
    from app.services.planner import planner_for, planner_held_out

    loaded, _ = scan_models(MODELS)
    advisor = Advisor()
    for model_id, checkpoint in loaded.items():
        evaluation = planner_held_out(checkpoint, planner_for(advisor, checkpoint))
        assert evaluation is not None, model_id
        assert evaluation.episodes == 100 and evaluation.command[:4] == [
            "python", "-m", "trainer", "evaluate-planner"
        ], model_id
