"""The manifest: everything needed to rebuild, trust and reproduce one trained policy.

Schema 2 types the validation and the held-out evaluation (:mod:`tbmsim.checkpoint.summary`);
schema 1 held them as free mappings. A schema-1 manifest is upgraded as it is read
(:func:`upgrade_schema_1`), so the checkpoints written before keep loading; every manifest
written now is schema 2.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from tbmsim.checkpoint.features import (
    FILE_PATTERN,
    OBSERVATION_FEATURES,
    RULE_FEATURES,
    FeatureCritic,
    RuleSpec,
)
from tbmsim.checkpoint.summary import (
    HeldOutEvaluation,
    RetrainSummary,
    SiteRules,
    ValidationSummary,
    ValueCalibration,
)

__all__ = [
    "MANIFEST_FILE",
    "MODEL_ID_PATTERN",
    "Manifest",
    "SCHEMA_VERSION",
    "upgrade_schema_1",
]

MANIFEST_FILE = "manifest.json"
MODEL_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
SCHEMA_VERSION = 2
Algorithm = Literal["TD3", "DDPG", "SAC", "PPO", "A2C"]


class Manifest(BaseModel):
    """Everything needed to rebuild, trust and reproduce one trained policy."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    schema_version: Literal[2] = SCHEMA_VERSION
    model_id: str = Field(pattern=MODEL_ID_PATTERN)
    algorithm: Algorithm
    net_arch: list[int] = Field(min_length=1, description="Actor hidden layer sizes.")
    critic_arch: list[int] | None = Field(
        None, description="Critic (Q or value net) hidden sizes; None: the same as net_arch."
    )
    activation: Literal["tanh", "relu"]
    critic_trained: bool = Field(
        True,
        description="False when only the actor was learned (e.g. behaviour cloning): the "
        "critic's weights are then meaningless and q_value() answers None.",
    )
    observation_features: list[str] = Field(default_factory=lambda: ["cutter_life"], min_length=1)
    feature_rule: RuleSpec | None = Field(
        None,
        description="The rule behind the rule_plan and critic_plan features (required by them, "
        "else None).",
    )
    feature_critic: FeatureCritic | None = Field(
        None, description="The critic behind the critic_plan feature (required by it, else None)."
    )
    observation_shape: list[int]
    action_shape: list[int]
    action_encoding: Literal["paper-flat"] = "paper-flat"
    site_config: dict[str, Any]
    preset: dict[str, Any]
    preset_name: str
    seeds: list[int]
    timesteps: int = Field(ge=0)
    validation: ValidationSummary | None = Field(
        None, description="The validation that picked this checkpoint."
    )
    evaluation: HeldOutEvaluation | None = Field(
        None, description="The held-out comparison with the rules (None: not evaluated)."
    )
    library_versions: dict[str, str] = Field(default_factory=dict)
    git_commit: str | None = None
    created_at: datetime
    parent_model_id: str | None = None
    feedback_rows: int = Field(0, ge=0)
    retrain: RetrainSummary | None = Field(
        None, description="What trainer retrain made the model from (None: not retrained)."
    )
    command: list[str] = Field(default_factory=list)
    weights_file: str = Field("policy.pt", pattern=FILE_PATTERN)
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    recipe: dict[str, Any] | None = Field(
        None,
        description="The site recipe's settings that made the model (trainer.recipe.preset; "
        "None: a Stable-Baselines3 preset made it).",
    )
    site_rules: SiteRules | None = Field(
        None, description="The rules tuned for the model's site; its baseline is their best."
    )
    value_margin: float | None = Field(
        None,
        ge=0,
        allow_inf_nan=False,
        description="Value lead the rule's plan needs to be advised over the model's, chosen on "
        "validation seeds (None: no value-based advice).",
    )
    value_calibration: ValueCalibration | None = Field(
        None, description="The trained critic against Monte-Carlo returns on held-out states."
    )
    stage_seconds: dict[str, float] = Field(
        default_factory=dict, description="Wall time of each training stage [s]."
    )

    @model_validator(mode="before")
    @classmethod
    def _upgrade(cls, data: Any) -> Any:
        if isinstance(data, dict) and "schema_version" in data:
            version = data["schema_version"]
            if version == 1:
                return upgrade_schema_1(data)
            if version != SCHEMA_VERSION:
                raise ValueError(
                    f"schema_version {version!r} is not one this code reads (1 or "
                    f"{SCHEMA_VERSION})"
                )
        return data

    @field_validator("observation_features")
    @classmethod
    def _known_features(cls, features: list[str]) -> list[str]:
        for name in features:
            if name not in OBSERVATION_FEATURES:
                raise ValueError(
                    f"unknown observation feature {name!r}; "
                    f"known: {', '.join(OBSERVATION_FEATURES)}"
                )
        if len(set(features)) != len(features):
            raise ValueError("an observation feature is listed twice")
        return features

    @model_validator(mode="after")
    def _rule_for_rule_plan(self) -> Manifest:
        users = [f for f in self.observation_features if f in RULE_FEATURES]
        if users and self.feature_rule is None:
            raise ValueError(
                f"feature_rule: the {users[0]} feature needs the rule it is built from"
            )
        if not users and self.feature_rule is not None:
            raise ValueError("feature_rule: given, but no observation feature uses it")
        uses_critic = "critic_plan" in self.observation_features
        if uses_critic and self.feature_critic is None:
            raise ValueError("feature_critic: the critic_plan feature needs the critic behind it")
        if not uses_critic and self.feature_critic is not None:
            raise ValueError("feature_critic: given, but no observation feature uses it")
        critic = self.feature_critic
        if critic is not None and critic.weights_file == self.weights_file:
            raise ValueError("feature_critic.weights_file: must differ from weights_file")
        return self

    @field_validator("net_arch", "critic_arch")
    @classmethod
    def _positive_sizes(cls, sizes: list[int] | None) -> list[int] | None:
        if sizes is not None and any(s < 1 for s in sizes):
            raise ValueError("layer sizes must be at least 1")
        return sizes


def upgrade_schema_1(data: dict[str, Any]) -> dict[str, Any]:
    """A schema-1 manifest's fields as schema 2 (a new mapping; ``data`` is left as it is).

    Schema 1 wrote ``validation`` as ``{}`` when there was none and, for research-made clones,
    as ``{"mean": ..., "episodes": ...}``; its ``evaluation`` named the rule compared against
    by name only (``best_rule_spec`` stays None). Their other keys are the schema-2 fields'.
    """
    upgraded = {**data, "schema_version": SCHEMA_VERSION}
    validation = data.get("validation")
    if isinstance(validation, dict):
        if not validation:
            upgraded["validation"] = None
        elif "mean" in validation and "mean_reward" not in validation:
            renamed = {**validation, "mean_reward": validation["mean"]}
            del renamed["mean"]
            upgraded["validation"] = renamed
    return upgraded
