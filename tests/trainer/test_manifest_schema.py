"""Manifest schema 2: the typed validation and held-out evaluation, schema-1 manifests still
loading, and ``trainer upgrade-manifest`` rewriting them.

The two schema-1 files under ``tests/fixtures`` are the shipped manifests as they were before
schema 2: one trainer-made (``td3-cpu-default``), one research-made (``bc-urgency-0``, whose
validation was ``{"mean": ..., "episodes": ...}``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from tbmsim.checkpoint import (
    SCHEMA_VERSION,
    CheckpointError,
    HeldOutEvaluation,
    Manifest,
    load_checkpoint,
)
from tbmsim.policies import best_rule
from trainer.__main__ import main

REPO = Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures"
SCHEMA_1 = {
    "td3-cpu-default": FIXTURES / "manifest_v1_td3_cpu_default.json",
    "bc-urgency-0": FIXTURES / "manifest_v1_bc_urgency_0.json",
}


def _schema_1_folder(tmp_path: Path, model_id: str) -> Path:
    """The schema-1 manifest with weights of its shapes: the shipped model's where it still
    ships, else (bc-urgency-0, research-made, removed in issue 14) a TD3 policy of the same
    network, whose SHA-256 the copied manifest then names."""
    folder = tmp_path / model_id
    folder.mkdir()
    shipped = REPO / "models" / model_id / "policy.pt"
    if shipped.exists():
        shutil.copy(shipped, folder / "policy.pt")
        shutil.copy(SCHEMA_1[model_id], folder / "manifest.json")
        return folder
    from service_fixtures import SpacesOnly
    from stable_baselines3 import TD3

    from tbmsim.checkpoint.files import save_tensors
    from trainer.agents import policy_weights

    raw = json.loads(SCHEMA_1[model_id].read_text())
    (obs,), (actions,) = raw["observation_shape"], raw["action_shape"]
    n = round(actions**0.5)
    agent = TD3("MlpPolicy", SpacesOnly(obs, n), seed=0, device="cpu",
                policy_kwargs={"net_arch": raw["net_arch"], "activation_fn": torch.nn.ReLU})
    raw["weights_sha256"] = save_tensors(policy_weights(agent), folder / "policy.pt")
    (folder / "manifest.json").write_text(json.dumps(raw, indent=2), encoding="utf-8")
    return folder


@pytest.mark.parametrize("model_id", sorted(SCHEMA_1))
def test_a_schema_1_manifest_still_loads_typed(tmp_path, model_id):
    raw = json.loads(SCHEMA_1[model_id].read_text())
    assert raw["schema_version"] == 1
    checkpoint = load_checkpoint(_schema_1_folder(tmp_path, model_id))
    manifest = checkpoint.manifest
    assert manifest.schema_version == SCHEMA_VERSION == 2
    old_mean = raw["validation"].get("mean_reward", raw["validation"].get("mean"))
    assert manifest.validation.mean_reward == old_mean
    assert manifest.validation.episodes == raw["validation"]["episodes"]
    evaluation = manifest.evaluation
    assert isinstance(evaluation, HeldOutEvaluation)
    assert evaluation.paired_difference.per_seed == raw["evaluation"]["paired_difference"][
        "per_seed"
    ]
    assert evaluation.best_rule == raw["evaluation"]["best_rule"]
    assert evaluation.best_rule_spec is None  # schema 1 named the rule only
    assert evaluation.model.mean_reward == raw["evaluation"]["model"]["mean_reward"]
    # The file itself is left as it was.
    written = json.loads((checkpoint.path / "manifest.json").read_text())
    assert written == {**raw, "weights_sha256": written["weights_sha256"]}


def test_upgrade_manifest_rewrites_schema_1_with_the_rules_kind_and_params(tmp_path, capsys):
    folder = _schema_1_folder(tmp_path, "td3-cpu-default")
    weights = (folder / "policy.pt").read_bytes()
    assert main(["upgrade-manifest", str(folder)]) == 0
    assert "upgraded to schema 2" in capsys.readouterr().out
    raw = json.loads((folder / "manifest.json").read_text())
    assert raw["schema_version"] == 2
    checkpoint = load_checkpoint(folder)
    rule = best_rule(config=checkpoint.site_config)
    spec = checkpoint.manifest.evaluation.best_rule_spec
    assert spec is not None and spec.kind == rule.kind and spec.params == rule.params()
    assert (folder / "policy.pt").read_bytes() == weights
    assert main(["upgrade-manifest", str(folder)]) == 0
    assert "schema 2 already" in capsys.readouterr().out


def test_an_unknown_schema_version_is_refused_naming_it(tmp_path):
    folder = _schema_1_folder(tmp_path, "td3-cpu-default")
    raw = json.loads((folder / "manifest.json").read_text())
    raw["schema_version"] = 3
    (folder / "manifest.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="schema_version 3 is not one this code reads"):
        load_checkpoint(folder)


def _evaluation() -> dict:
    raw = json.loads(SCHEMA_1["td3-cpu-default"].read_text())
    return Manifest.model_validate(raw).evaluation.model_dump(mode="json")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda e: e["paired_difference"].update(versus="another rule"), "is not best_rule"),
        (lambda e: e["paired_difference"]["per_seed"].pop(), "per_seed holds 99 values, n is 100"),
        (lambda e: e.update(episodes=50), "paired_difference.n 100 is not episodes 50"),
        (lambda e: e.update(unknown_field=1), "unknown_field"),
        (lambda e: e["model"].pop("mean_reward"), "model.mean_reward"),
    ],
)
def test_an_inconsistent_evaluation_is_refused(change, message):
    evaluation = _evaluation()
    HeldOutEvaluation.model_validate(evaluation)
    change(evaluation)
    with pytest.raises(ValueError, match=message):
        HeldOutEvaluation.model_validate(evaluation)
