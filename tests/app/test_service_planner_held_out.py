"""The planner measured per model (``python -m trainer evaluate-planner MODEL --write``) and what
the service does with the measurement: it reports it with every planned answer, warns where the
planner was not measured with the model, and advises the rule's plan at entries where the
planner lost to the rule (docs/service.md, "The planner")."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from app_support import SMALL_N, SMALL_SITE

from tbmsim.checkpoint import (
    PLANNER_EVALUATION_FILE,
    CheckpointError,
    load_checkpoint,
    read_planner_evaluation,
)
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE, run_episode
from tbmsim.policies import best_rule
from trainer.__main__ import main as trainer_main
from trainer.planner_evaluation import planner_rule, store_planner_evaluation

MODEL = "small-idle"
# Entry states of the small site (a cutter at 0) where the planner's plan is not the rule's.
OVERRULED = [[0.0, 0.9, 0.35, 0.12, 0.3], [0.5, 0.0, 0.3, 0.2, 0.06], [0.0, 0.0, 0.4, 0.1, 0.2]]


@pytest.fixture(scope="module")
def measured(models_dir: Path, tmp_path_factory) -> Path:
    """A models folder holding a copy of small-idle measured by the command, 2 episodes."""
    root = tmp_path_factory.mktemp("measured-models")
    shutil.copytree(models_dir / MODEL, root / MODEL)
    (root / "DEFAULT").write_text(MODEL, encoding="utf-8")
    code = trainer_main(["evaluate-planner", str(root / MODEL), "--episodes", "2", "--write"])
    assert code == 0
    return root


def _post(client, life, **extra):
    response = client.post("/recommend", json={"cutter_life": life, "planner": "rollout", **extra})
    assert response.status_code == 200, response.text
    return response.json()


def _rewrite(folder: Path, **changes) -> None:
    path = folder / PLANNER_EVALUATION_FILE
    evaluation = json.loads(path.read_text(encoding="utf-8"))
    for key, value in changes.items():
        evaluation[key] = value
    path.write_text(json.dumps(evaluation), encoding="utf-8")


def test_the_command_writes_the_episodes_it_played(measured):
    evaluation = read_planner_evaluation(measured / MODEL)
    assert evaluation is not None and evaluation.episodes == 2
    assert list(evaluation.seeds) == [TEST_SEED_BASE, TEST_SEED_BASE + 1]
    checkpoint = load_checkpoint(measured / MODEL)
    assert evaluation.weights_sha256 == checkpoint.manifest.weights_sha256
    assert evaluation.site_sha256 == checkpoint.site_sha256
    rule_name = best_rule(config=SMALL_SITE).name
    assert evaluation.best_rule == rule_name == planner_rule(checkpoint).name
    assert evaluation.command[:4] == ["python", "-m", "trainer", "evaluate-planner"]
    # The rule's rewards, played again here, are the ones the pairs were taken against.
    env = CutterChangingEnv(config=SMALL_SITE)
    rule = [run_episode(planner_rule(checkpoint), env, s).total_reward for s in evaluation.seeds]
    assert np.mean(rule) == pytest.approx(evaluation.mean_reward["rule"], abs=1e-9)
    pairs = evaluation.planner_minus_rule
    assert np.mean(pairs.per_seed) == pytest.approx(pairs.mean, abs=1e-9)
    assert pairs.mean == pytest.approx(
        evaluation.mean_reward["planner"] - evaluation.mean_reward["rule"], abs=1e-9
    )
    assert 0 < evaluation.overruled <= evaluation.decisions


def test_the_service_reports_the_measurement_with_every_planned_answer(make_client, measured):
    evaluation = read_planner_evaluation(measured / MODEL)
    client = make_client(models_dir=measured)
    entry = _post(client, OVERRULED[0])
    report = entry["planner"]
    assert report["entry"] is True
    held_out = report["held_out"]
    assert held_out["episodes"] == 2 and held_out["seed"] == TEST_SEED_BASE
    assert held_out["planner_minus_rule"]["mean"] == pytest.approx(
        evaluation.planner_minus_rule.mean
    )
    assert held_out["planner_minus_rule"]["versus"] == entry["baseline"]["policy"]
    assert not any("not been measured" in w for w in entry["warnings"])
    elsewhere = _post(client, [0.9, 0.8, 0.7, 0.6, 0.5])
    assert elsewhere["planner"]["entry"] is False
    assert elsewhere["planner"]["held_out"] == held_out


def test_an_unmeasured_planner_says_so(client):
    life = [1.0, 0.0, 0.3, 0.05, 0.9][:SMALL_N]
    answer = _post(client, life, model=MODEL)
    assert answer["planner"]["held_out"] is None
    assert answer["recommended_source"] == "planner"
    assert any(
        "has not been measured with model small-idle" in w and "evaluate-planner" in w
        for w in answer["warnings"]
    )


def test_a_planner_that_lost_to_the_rule_does_not_overrule_it(make_client, measured, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(measured, root)
    # Lost to the rule, not to the model (as a model far below its rule can make it).
    _store_with(root, planner_minus_rule=(-0.5, -0.6, -0.4), planner_minus_model=(0.1, 0.0, 0.2))
    client = make_client(models_dir=root)
    overruled = 0
    for life in OVERRULED:
        answer = _post(client, life)
        assert answer["planner"]["held_out"]["planner_minus_rule"]["mean"] == -0.5
        if answer["planner"]["overrules_rule"]:
            overruled += 1
            assert answer["recommended_source"] == "baseline"
            assert any(
                "scored -0.50 [-0.60, -0.40] per episode against" in w
                and "the rule's is advised" in w
                for w in answer["warnings"]
            )
        else:
            assert answer["recommended_source"] == "planner"
    assert overruled > 0, "the states must include one where the planner overrules the rule"


def _store_with(root: Path, **pairs) -> None:
    """The measured evaluation with some paired differences replaced (mean, low, high)."""
    evaluation = read_planner_evaluation(root / MODEL)
    update = {}
    for name, (mean, low, high) in pairs.items():
        update[name] = getattr(evaluation, name).model_copy(update={
            "mean": mean, "ci95_low": low, "ci95_high": high, "per_seed": [mean, mean],
        })
    store_planner_evaluation(load_checkpoint(root / MODEL), evaluation.model_copy(update=update))


def test_a_planner_that_lost_to_the_model_leaves_the_models_advice(make_client, measured, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(measured, root)
    _store_with(root, planner_minus_model=(-0.2, -0.3, -0.1))
    client = make_client(models_dir=root)
    for life in OVERRULED:
        plain = client.post("/recommend", json={"cutter_life": life}).json()
        planned = _post(client, life)
        # The idle model never acts, so the planner's plan always differs from the model's.
        assert planned["planner"]["entry"] is True and planned["planner"]["chosen"] is not None
        for key in ("replace", "move", "recommended_source", "estimated_reward", "baseline"):
            assert planned[key] == plain[key], key
        assert planned["warnings"][:-1] == plain["warnings"]
        assert "scored -0.20 [-0.30, -0.10] per episode against the model alone" in (
            planned["warnings"][-1]
        )


@pytest.mark.parametrize(
    "changes",
    [
        {"weights_sha256": "0" * 64},
        {"site_sha256": "1" * 64},
        {"best_rule": "urgency(horizon=1, urgency=1, span_bonus=0)"},
        {"planner": {"futures": 2}},
    ],
    ids=["other-weights", "other-site", "other-rule", "other-settings"],
)
def test_a_measurement_of_another_planner_or_model_is_not_used(
    make_client, measured, tmp_path, changes
):
    root = tmp_path / "models"
    shutil.copytree(measured, root)
    if "best_rule" in changes:
        path = root / MODEL / PLANNER_EVALUATION_FILE
        evaluation = json.loads(path.read_text(encoding="utf-8"))
        for pair in ("planner_minus_rule", "model_minus_rule"):
            evaluation[pair]["versus"] = changes["best_rule"]
        path.write_text(json.dumps(evaluation), encoding="utf-8")
    if "planner" in changes:
        path = root / MODEL / PLANNER_EVALUATION_FILE
        changes = {"planner": {**json.loads(path.read_text())["planner"], **changes["planner"]}}
    _rewrite(root / MODEL, **changes)
    client = make_client(models_dir=root)
    answer = _post(client, OVERRULED[0])
    assert answer["planner"]["held_out"] is None
    assert any("has not been measured" in w for w in answer["warnings"])


def test_a_malformed_measurement_refuses_the_folder_naming_the_field(
    make_client, measured, tmp_path
):
    root = tmp_path / "models"
    shutil.copytree(measured, root)
    _rewrite(root / MODEL, episodes=0)
    with pytest.raises(CheckpointError, match=r"planner_evaluation.json: .*episodes"):
        load_checkpoint(root / MODEL)
    shutil.copytree(measured / MODEL, root / "fine")
    manifest = json.loads((root / "fine" / "manifest.json").read_text())
    manifest["model_id"] = "fine"
    (root / "fine" / "manifest.json").write_text(json.dumps(manifest))
    (root / "DEFAULT").write_text("fine", encoding="utf-8")
    body = make_client(models_dir=root).get("/models").json()
    assert "planner_evaluation.json" in body["errors"][MODEL]
    assert "episodes" in body["errors"][MODEL]


def test_the_command_refuses_bad_arguments_in_one_line(measured, capsys):
    assert trainer_main(["evaluate-planner", str(measured / MODEL), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--episodes" in err[0] and "at least 2" in err[0]
    assert trainer_main(["evaluate-planner", "no-such-model", "--episodes", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-model" in err[0]


def test_an_evaluation_of_one_model_is_not_stored_with_another(measured, models_dir, tmp_path):
    from trainer.training import TrainerError

    evaluation = read_planner_evaluation(measured / MODEL)
    folder = tmp_path / "small-replace"
    shutil.copytree(models_dir / "small-replace", folder)
    with pytest.raises(TrainerError, match="is of model small-idle"):
        store_planner_evaluation(load_checkpoint(folder), evaluation)
    assert not (folder / PLANNER_EVALUATION_FILE).exists()


def test_a_reload_picks_up_a_new_measurement(make_client, models_dir, measured, tmp_path):
    root = tmp_path / "models"
    root.mkdir()
    shutil.copytree(models_dir / MODEL, root / MODEL)
    (root / "DEFAULT").write_text(MODEL, encoding="utf-8")
    client = make_client(models_dir=root)
    assert _post(client, OVERRULED[0])["planner"]["held_out"] is None
    shutil.copy(measured / MODEL / PLANNER_EVALUATION_FILE, root / MODEL)
    assert client.post("/models/reload").status_code == 200
    assert _post(client, OVERRULED[0])["planner"]["held_out"]["episodes"] == 2
