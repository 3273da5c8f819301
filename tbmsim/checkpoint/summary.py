"""What a manifest says about how well its policy did: validation while it trained, and the
held-out comparison with a rule that the trainer writes and the service reads (schema 2).

Both are typed, with every field named: a later field is added here as an explicit optional
field (so older manifests keep validating), never as a free-form mapping.
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from tbmsim.checkpoint.features import RuleSpec
from tbmsim.evaluation import EvaluationResult, paired_interval

__all__ = [
    "AgentValidation",
    "CalibrationFigures",
    "HeldOutEvaluation",
    "PLANNER_EVALUATION_FILE",
    "PairedDifference",
    "ParentComparison",
    "PlannerDecisionTimes",
    "PlannerEvaluation",
    "PolicyRow",
    "RetrainSummary",
    "SiteRules",
    "TunedRule",
    "ValidationSummary",
    "ValueCalibration",
]


class _Summary(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _figures(result: EvaluationResult) -> dict[str, float]:
    """The per-episode means a validation and a held-out row both record."""
    return {
        "mean_reward": result.reward.mean,
        "std_reward": result.reward.std,
        "min_reward": result.reward.min,
        "replaced_per_stroke": result.replaced.mean,
        "moved_per_stroke": result.moved.mean,
        "broken_per_stroke": result.broken.mean,
        "entries": result.entries_stat.mean,
    }


class AgentValidation(_Summary):
    """One of several agents trained for a run (``trainer train --seeds N``)."""

    seed: int
    best_validation_reward: float
    timesteps: int


class TunedRule(_Summary):
    """One rule kind's best parameters on the training seeds and its mean reward there."""

    params: dict[str, float | int | bool | None] = Field(default_factory=dict)
    train_mean_reward: float = Field(allow_inf_nan=False)


class SiteRules(_Summary):
    """The rules tuned for the model's own site (``tbmsim tune-rules``'s settings, carried by
    the model): the service's baseline and every evaluation of the model use their ``best``."""

    best: str = Field(min_length=1, max_length=64, description="The best kind on training.")
    training_seeds: dict[str, int] = Field(
        default_factory=dict, description="``first`` seed and ``episodes`` of the tuning."
    )
    rules: dict[str, TunedRule] = Field(min_length=1, description="Every kind tuned.")

    @model_validator(mode="after")
    def _best_is_tuned(self) -> SiteRules:
        if self.best not in self.rules:
            raise ValueError(f"best: {self.best!r} is not one of the tuned rules")
        return self

    def spec(self, kind: str | None = None) -> RuleSpec:
        """The tuned rule of ``kind`` (default: the best) as a :class:`RuleSpec`."""
        kind = self.best if kind is None else kind
        return RuleSpec(kind=kind, params=dict(self.rules[kind].params))


class CalibrationFigures(_Summary):
    """Predicted value against the Monte-Carlo return on a set of states."""

    states: int = Field(ge=0)
    correlation: float | None = None
    mean_error: float | None = Field(None, description="Mean of predicted minus actual.")
    mean_abs_error: float | None = None
    mean_return: float | None = Field(None, description="Mean discounted return.")


class ValueCalibration(_Summary):
    """The trained critic's value of the model's own plans against their discounted
    Monte-Carlo return on held-out episodes (the last strokes of each left out)."""

    episodes: int = Field(ge=1)
    first_seed: int
    policy: str = Field(description="The policy whose plans were played and valued.")
    all_states: CalibrationFigures
    entry_states: CalibrationFigures = Field(description="States where that policy acts.")


class ValidationSummary(_Summary):
    """The validation that picked the checkpoint: the deterministic policy on validation seeds
    (``tbmsim.evaluation.VALIDATION_SEED_BASE`` on), never on training or held-out episodes."""

    seed: int | None = Field(
        None, description="First validation seed (None: not recorded, schema-1 research models)."
    )
    episodes: int = Field(ge=1)
    mean_reward: float = Field(description="Mean episode reward of the kept checkpoint.")
    timesteps: int | None = Field(None, ge=0, description="Training steps at that validation.")
    std_reward: float | None = None
    min_reward: float | None = None
    replaced_per_stroke: float | None = None
    moved_per_stroke: float | None = None
    broken_per_stroke: float | None = None
    entries: float | None = Field(None, description="Cutterhead entries per episode.")
    rule_mean_reward: float | None = Field(
        None, description="The site's rule on the same validation episodes (the recipe)."
    )
    kept_seed: int | None = Field(None, description="With several agents: the one kept.")
    agents: list[AgentValidation] | None = Field(
        None, description="With several agents: each one's best validation."
    )

    @classmethod
    def of(cls, result: EvaluationResult, seed: int, timesteps: int | None) -> ValidationSummary:
        return cls(
            seed=seed, episodes=len(result.seeds), timesteps=timesteps, **_figures(result)
        )


class PolicyRow(_Summary):
    """One policy on the held-out episodes: the columns of the paper's Table 3."""

    policy: str
    mean_reward: float = Field(description="Per episode.")
    std_reward: float
    min_reward: float
    replaced_per_stroke: float
    moved_per_stroke: float
    broken_per_stroke: float
    entries: float = Field(description="Cutterhead entries per episode.")
    bearing_failures: float = Field(description="Per episode.")

    @classmethod
    def of(cls, result: EvaluationResult) -> PolicyRow:
        return cls(
            policy=result.policy,
            bearing_failures=result.bearing_failures_stat.mean,
            **_figures(result),
        )


class PairedDifference(_Summary):
    """Model minus rule, episode by episode on the same seeds: the mean and its 95% t interval
    (None with fewer than 2 episodes)."""

    versus: str = Field(description="The rule's name.")
    mean: float
    ci95_low: float | None
    ci95_high: float | None
    n: int = Field(ge=1)
    per_seed: list[float] = Field(description="Each seed's difference, in seed order.")

    @model_validator(mode="after")
    def _one_per_episode(self) -> PairedDifference:
        if len(self.per_seed) != self.n:
            raise ValueError(f"per_seed holds {len(self.per_seed)} values, n is {self.n}")
        return self

    @classmethod
    def between(cls, model: EvaluationResult, rule: EvaluationResult) -> PairedDifference:
        if model.seeds != rule.seeds:
            raise ValueError("a paired comparison needs the same seeds on both sides")
        differences = np.asarray(model.episode_reward) - np.asarray(rule.episode_reward)
        return cls.of(differences, rule.policy)

    @classmethod
    def of(cls, differences: np.ndarray | list[float], versus: str) -> PairedDifference:
        """From the per-seed differences themselves (in seed order)."""
        paired = paired_interval(differences)
        return cls(
            versus=versus,
            mean=paired["mean"],
            ci95_low=None if math.isnan(paired["low"]) else paired["low"],
            ci95_high=None if math.isnan(paired["high"]) else paired["high"],
            n=paired["n"],
            per_seed=[float(d) for d in differences],
        )

    @property
    def significant(self) -> bool:
        """True when the whole 95% interval lies on one side of 0."""
        if self.ci95_low is None or self.ci95_high is None:
            return False
        return self.ci95_low > 0 or self.ci95_high < 0


class HeldOutEvaluation(_Summary):
    """A model and every rule on the same held-out episodes (``tbmsim.evaluation.TEST_SEED_BASE``
    on, unless ``seed`` says otherwise), and the model paired against the best rule: written by
    ``trainer evaluate --write-manifest`` (and ``train``/``retrain --test-episodes``), read by the
    service, which advises the rule's plan where the model lost to its own rule."""

    seed: int = Field(description="First episode seed; the episodes are seed .. seed+episodes-1.")
    episodes: int = Field(ge=1)
    strokes_per_episode: int = Field(ge=1)
    evaluated_at: datetime
    model: PolicyRow
    rules: list[PolicyRow] = Field(description="Every rule kind with its tuned settings.")
    best_rule: str = Field(description="The rule compared against, by name.")
    best_rule_spec: RuleSpec | None = Field(
        None,
        description="The same rule by kind and parameters (None: a schema-1 manifest, which "
        "named it only).",
    )
    rule_settings: str | None = Field(
        None,
        description="The rule settings file the rules came from (None: the rules tuned for "
        "the model's site that its manifest carries, else the repo's).",
    )
    paired_difference: PairedDifference
    command: list[str] = Field(default_factory=list, description="The command that stored it.")

    @model_validator(mode="after")
    def _paired_with_the_best_rule(self) -> HeldOutEvaluation:
        if self.paired_difference.versus != self.best_rule:
            raise ValueError(
                f"paired_difference.versus {self.paired_difference.versus!r} is not best_rule "
                f"{self.best_rule!r}"
            )
        if self.paired_difference.n != self.episodes:
            raise ValueError(
                f"paired_difference.n {self.paired_difference.n} is not episodes {self.episodes}"
            )
        return self

    @property
    def seeds(self) -> range:
        return range(self.seed, self.seed + self.episodes)

    @property
    def best_rule_row(self) -> PolicyRow | None:
        """The best rule's own row among ``rules`` (None when it is not one of them)."""
        return next((row for row in self.rules if row.policy == self.best_rule), None)

    @classmethod
    def compare(
        cls,
        model: EvaluationResult,
        rules: list[EvaluationResult],
        best: EvaluationResult,
        best_rule: Any,
        *,
        strokes_per_episode: int,
        evaluated_at: datetime,
        rule_settings: str | None = None,
    ) -> HeldOutEvaluation:
        """The summary of ``model`` and ``rules`` evaluated on the same seeds, paired against
        ``best`` (the result of the rule ``best_rule``)."""
        return cls(
            seed=model.seeds[0],
            episodes=len(model.seeds),
            strokes_per_episode=strokes_per_episode,
            evaluated_at=evaluated_at,
            model=PolicyRow.of(model),
            rules=[PolicyRow.of(r) for r in rules],
            best_rule=best_rule.name,
            best_rule_spec=RuleSpec.of(best_rule),
            rule_settings=rule_settings,
            paired_difference=PairedDifference.between(model, best),
        )


class ParentComparison(_Summary):
    """A retrained model against its parent, both played on the same held-out episodes of the
    retrain's site (the parent as it is served: its own observation, rule and critic). The
    paired interval decides ``trainer retrain --promote``: only a model whose interval is not
    below 0 replaces the default."""

    parent_model_id: str
    seed: int = Field(description="First episode seed; the episodes are seed .. seed+episodes-1.")
    episodes: int = Field(ge=1)
    model_mean_reward: float
    parent_mean_reward: float
    paired_difference: PairedDifference = Field(description="Model minus parent, per seed.")

    @model_validator(mode="after")
    def _paired_with_the_parent(self) -> ParentComparison:
        if self.paired_difference.n != self.episodes:
            raise ValueError(
                f"paired_difference.n {self.paired_difference.n} is not episodes {self.episodes}"
            )
        return self

    @property
    def not_worse(self) -> bool:
        """True when the paired 95% interval is not below 0 (its low end is at least 0)."""
        low = self.paired_difference.ci95_low
        return low is not None and low >= 0.0


class RetrainSummary(_Summary):
    """What ``trainer retrain`` made this model from: its parent, the feedback rows it used
    and the site it continued on."""

    parent_model_id: str
    feedback_source: str = Field(description="The export file or database URL (no password).")
    feedback_ids: list[int] = Field(description="The feedback rows used, by id.")
    demonstration_ids: list[int] = Field(
        default_factory=list,
        description="Of those, the rows whose performed plan was learned from as a "
        "demonstration (it scored at least the rule's plan on sampled futures).",
    )
    measured_next_states: int = Field(
        ge=0, description="Rows whose next state is the machine's next stored stroke."
    )
    site_file: str | None = Field(None, description="``--site``'s file (None: the parent's).")
    site_sha256: str = Field(
        pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the site's canonical JSON."
    )
    versus_parent: ParentComparison | None = Field(
        None, description="The paired held-out comparison with the parent (None: not run)."
    )


PLANNER_EVALUATION_FILE = "planner_evaluation.json"


class PlannerDecisionTimes(_Summary):
    """Seconds per entry decision inside the evaluation (beside other work on shared cores)."""

    p50: float = Field(ge=0)
    p99: float = Field(ge=0)
    max: float = Field(ge=0)


class PlannerEvaluation(_Summary):
    """The rollout planner of ``POST /recommend`` (``"planner": "rollout"``) with this model on
    held-out episodes: the planner's plan at every entry state, the model's elsewhere, paired
    per seed against the model's best rule and against the model alone. Written by
    ``python -m trainer evaluate-planner MODEL --write`` into the model's folder as
    ``planner_evaluation.json``; read by the service, which reports it with every planned answer
    and advises the rule's plan at entries where the planner lost to the rule. It holds for the
    model whose weights, site and planner settings it names, and for no other."""

    schema_version: Literal[1] = 1
    model_id: str
    weights_sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="The model's weights.")
    site_sha256: str = Field(
        pattern=r"^[0-9a-f]{64}$", description="SHA-256 of the model's site's canonical JSON."
    )
    seed: int = Field(description="First episode seed; the episodes are seed .. seed+episodes-1.")
    episodes: int = Field(ge=1)
    strokes_per_episode: int = Field(ge=1)
    evaluated_at: datetime
    planner: dict[str, Any] = Field(
        description="The planner's settings (tbmsim.planner.RolloutPlanner.describe()); the "
        "service uses this evaluation only for a planner with the same."
    )
    best_rule: str = Field(description="The rule the planner continues with and is paired with.")
    mean_reward: dict[Literal["rule", "model", "planner"], float]
    entries_per_episode: dict[Literal["rule", "model", "planner"], float]
    replaced_per_episode: dict[Literal["rule", "model", "planner"], float]
    planner_minus_rule: PairedDifference
    planner_minus_model: PairedDifference
    model_minus_rule: PairedDifference
    decisions: int = Field(ge=0, description="Entry states the planner decided.")
    overruled: int = Field(ge=0, description="Of those, where its plan was not the rule's.")
    decision_seconds: PlannerDecisionTimes | None = Field(
        description="None where the planner decided no entry."
    )
    command: list[str] = Field(default_factory=list, description="The command that wrote it.")

    @model_validator(mode="after")
    def _paired_on_the_same_episodes(self) -> PlannerEvaluation:
        for name in ("planner_minus_rule", "planner_minus_model", "model_minus_rule"):
            paired = getattr(self, name)
            if paired.n != self.episodes:
                raise ValueError(f"{name}.n {paired.n} is not episodes {self.episodes}")
        for name in ("planner_minus_rule", "model_minus_rule"):
            if getattr(self, name).versus != self.best_rule:
                raise ValueError(f"{name}.versus is not best_rule {self.best_rule!r}")
        if self.overruled > self.decisions:
            raise ValueError(f"overruled {self.overruled} exceeds decisions {self.decisions}")
        return self

    @property
    def seeds(self) -> range:
        return range(self.seed, self.seed + self.episodes)
