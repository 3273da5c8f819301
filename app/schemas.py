"""Request and response bodies of the API (pydantic v2), named by role.

Cutter vectors are checked here for what needs no model (finite numbers in [0, 1], index
ranges); their length is checked against the model's cutter count in the route, which answers
422 naming ``cutter_life`` when it does not match.
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationInfo, field_validator
from pydantic_core import PydanticCustomError

from tbmsim.actions import Plan, plan_from_json

MAX_CUTTERS = 1024
MAX_TEXT = 2000
# Bounds far outside any TBM (a few to 20 mm/rev, up to about 30,000 kN) that still refuse
# unit mistakes by orders of magnitude.
MAX_PENETRATION = 1000.0
MAX_THRUST = 1e6


def json_number(value: object) -> object:
    # The schema says number or integer; pydantic's lax mode would also take true/false and
    # numeric strings ("5") as numbers. An integral float (6.0) stays: JSON Schema calls it an
    # integer too, and pydantic takes it as one.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise PydanticCustomError(
            "number_type",
            "Input should be a number, not {kind}",
            {"kind": "a boolean" if isinstance(value, bool) else type(value).__name__},
        )
    return value


Number = BeforeValidator(json_number)
Life = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False), Number]
CutterIndex = Annotated[int, Field(ge=0, lt=MAX_CUTTERS), Number]
ModelId = Annotated[str, Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9._-]+$")]


# What the service refuses in ids, names and free text, written as the patterns the schema
# states, so that a client built from /openapi.json knows it and the validation is the schema's.
# PostgreSQL text cannot hold U+0000 (storing or even comparing with it is a driver error, a
# 500) while SQLite takes it: refused on both so that they answer alike. Other control
# characters (line breaks, tabs) are stored as sent.
NO_NUL = r"^[^\x00]*$"
UUID_PATTERN = r"^[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}$"
PATTERN_MESSAGES = {
    NO_NUL: "must not contain the NUL character (U+0000)",
    UUID_PATTERN: "must be a UUID such as c0273a0c-e7b8-4551-bfa5-bae9fa17d21f",
}
"""The sentence a 422 gives for each pattern (app.api.errors), instead of the regex."""

NoNul = Field(pattern=NO_NUL)
TbmId = Annotated[str, Field(min_length=1, max_length=128), NoNul]
OperatorName = Annotated[str, Field(max_length=200), NoNul]
RecommendationId = Annotated[
    str,
    Field(
        pattern=UUID_PATTERN,
        json_schema_extra={"format": "uuid"},
        description="The recommendation_id POST /recommend answered with.",
    ),
]

# RFC 3339 (the schema's `date-time`): a full date, a time to the second and a zone. Stricter
# than pydantic's datetime, which also takes numbers as Unix times ("0.5") and dates alone.
_RFC3339 = re.compile(
    r"\d{4}-\d{2}-\d{2}[Tt]\d{2}:\d{2}:\d{2}(\.\d+)?([Zz]|[+-]\d{2}:\d{2})", re.ASCII
)
DATE_TIME_MESSAGE = "must be an RFC 3339 date-time with a time zone, e.g. 2026-12-12T10:00:00Z"


def rfc3339(value: object) -> object:
    if isinstance(value, datetime):
        return value
    if not isinstance(value, str) or _RFC3339.fullmatch(value) is None:
        raise PydanticCustomError("datetime_format", DATE_TIME_MESSAGE)
    text = value.upper().replace("Z", "+00:00")
    try:
        return datetime.fromisoformat(text)
    except ValueError as err:  # a 30th of February, a leap second, an hour 24
        raise PydanticCustomError(
            "datetime_format", "{rule} ({reason})", {"rule": DATE_TIME_MESSAGE, "reason": str(err)}
        ) from None


DateTime = Annotated[datetime, BeforeValidator(rfc3339)]
Decision = Literal["accepted", "rejected", "modified"]
RecommendedSource = Literal["model", "baseline", "planner"]
# A per-request planner of POST /recommend (docs/service.md, "The planner").
PlannerName = Literal["rollout"]


class _Body(BaseModel):
    # Unknown fields are refused so that a typo ("blocky_brokn") is not silently ignored.
    model_config = ConfigDict(extra="forbid")


def _unique(values: list[int], field: str) -> list[int]:
    seen: set[int] = set()
    for v in values:
        if v in seen:
            raise ValueError(f"cutter {v} is listed more than once in {field}")
        seen.add(v)
    return values


class MoveSpec(_Body):
    """Move the cutter at ``from`` to position ``to`` (nearer the centre: ``to < from``)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    source: CutterIndex = Field(alias="from", description="Index of the cutter to move.")
    target: CutterIndex = Field(alias="to", description="Index it goes to (< from).")


class PlanSpec(_Body):
    """A plan: cutters to replace and cutters to move inward."""

    # uniqueItems: a cutter listed twice is refused (Plan.validate), and the schema says so.
    replace: list[CutterIndex] = Field(
        default_factory=list, max_length=MAX_CUTTERS, json_schema_extra={"uniqueItems": True}
    )
    move: list[MoveSpec] = Field(default_factory=list, max_length=MAX_CUTTERS)

    def to_plan(self) -> Plan:
        """The plan (not yet checked against a cutterhead: :meth:`Plan.validate`)."""
        return plan_from_json(
            {"replace": self.replace, "move": [m.model_dump(by_alias=True) for m in self.move]}
        )


class RecommendRequest(_Body):
    cutter_life: list[Life] = Field(
        min_length=2,
        max_length=MAX_CUTTERS,
        description="Life of each cutter in [0, 1] (1 new, 0 broken), index 0 the centre-most; "
        "exactly as many as the model's cutterhead has.",
    )
    model: ModelId | None = Field(
        None,
        description="Model id; default: the model TBM_FLEET maps this tbm_id to, else the "
        "active model.",
    )
    blocky_broken: list[CutterIndex] = Field(
        default_factory=list,
        max_length=MAX_CUTTERS,
        json_schema_extra={"uniqueItems": True},
        description="Cutters that blocky rock broke in the last stroke (bearing-failure term).",
    )
    tbm_id: TbmId | None = Field(
        None,
        description="Which machine; links successive strokes. With `stroke` it keys the "
        "machine's ledger: a retry of a stored (tbm_id, stroke) with the same body gets the "
        "stored answer, a different body or a stroke below the machine's latest a 409. A new "
        "drive or a reset stroke counter starts under a new tbm_id.",
    )
    stroke: Annotated[int, Field(ge=0, le=10**9), Number] | None = Field(
        None, description="The machine's stroke counter; never goes back."
    )
    penetration: (
        Annotated[float, Field(gt=0.0, le=MAX_PENETRATION, allow_inf_nan=False), Number] | None
    ) = Field(
        None,
        description="Mean penetration (mm per cutterhead revolution) of the stroke just bored, "
        "the one whose wear cutter_life shows; read by `trainer calibrate`.",
    )
    thrust: Annotated[float, Field(ge=0.0, le=MAX_THRUST, allow_inf_nan=False), Number] | None = (
        Field(None, description="Mean cutterhead thrust (kN) of that stroke, for the record.")
    )
    planner: PlannerName | None = Field(
        None,
        description="'rollout': at an entry state (some cutter at 0) the plan is chosen by the "
        "rollout planner over sampled futures of the model's site (the answer's plan, with "
        "`planner` saying why); elsewhere the model answers as without it. Default: the model "
        "alone.",
    )
    strokes_left: Annotated[int, Field(ge=1, le=10**9), Number] | None = Field(
        None,
        description="Strokes left to the end of the drive (breakthrough), this one included, "
        "where the site knows it; read by the planner only. A drive that ends within the "
        "planner's horizon cuts its futures at the end, and the life cutters have left then "
        "is worth nothing, so it renews no cutter for strokes that will never be bored. "
        "Default: the drive goes on.",
    )

    @field_validator("blocky_broken")
    @classmethod
    def _blocky_unique(cls, v: list[int]) -> list[int]:
        return _unique(v, "blocky_broken")


class EvaluateRequest(PlanSpec):
    cutter_life: list[Life] = Field(min_length=2, max_length=MAX_CUTTERS)
    blocky_broken: list[CutterIndex] = Field(
        default_factory=list, max_length=MAX_CUTTERS, json_schema_extra={"uniqueItems": True}
    )
    model: ModelId | None = Field(
        None, description="Model whose site settings score the plan; default: the active model."
    )

    @field_validator("blocky_broken")
    @classmethod
    def _blocky_unique(cls, v: list[int]) -> list[int]:
        return _unique(v, "blocky_broken")


class ModelRef(BaseModel):
    id: str
    algorithm: str


class PlanScore(BaseModel):
    """A plan with what it leads to on the requested state."""

    model_config = ConfigDict(populate_by_name=True)

    replace: list[int]
    move: list[MoveSpec]
    enter_cutterhead: bool
    cutter_life_after: list[float]
    estimated_reward: float = Field(description="Reward (eq. 4-6) of this plan on this state.")
    good_cutters_after: int
    bearing_failure: bool
    warnings: list[str]
    cutters_changed: int = Field(
        description="Cutters this plan changes: each replaced, and each moved (a new cutter goes "
        "in behind it)."
    )
    downtime_minutes: float | None = Field(
        description="The stop this plan costs in the site's units: one cutterhead entry plus "
        "each change (the model's site_config entry_minutes and cutter_change_minutes); 0 "
        "without an entry; null where the site gives no minutes."
    )
    cutter_cost: float | None = Field(
        description="New cutters times the site's cutter_price; null where the site gives none."
    )


class PlanValues(BaseModel):
    """The model's trained TD3 critic on this state (docs/service.md, "Values")."""

    model: float = Field(description="Q of the model's plan: its discounted return from here.")
    baseline: float = Field(description="Q of the rule's plan (then the model's policy).")
    do_nothing: float = Field(description="Q of entering nothing now (then the model's policy).")
    value_margin: float = Field(
        description="Lead the rule's plan needs to be advised over the model's (chosen on "
        "validation seeds; 1e9: always the model's)."
    )


class PlannerCandidate(BaseModel):
    """One candidate plan of an entry, scored by the rollout planner on its sampled futures."""

    name: str = Field(description="Its family: 'rule' (the rule's own plan), 'broken', ...")
    replace: list[int]
    advantage: float = Field(
        description="Mean return over the rule's plan on the sampled futures (per episode)."
    )
    standard_error: float = Field(description="Standard error of that mean (paired futures).")


class PlannerPaired(BaseModel):
    """One paired difference per episode on the same held-out seeds, with its 95% t interval."""

    versus: str = Field(description="What the planner (or the model) is paired with.")
    mean: float
    ci95_low: float | None
    ci95_high: float | None


class PlannerHeldOut(BaseModel):
    """The planner with this model on held-out episodes of its site (`python -m trainer
    evaluate-planner MODEL --write`, the model folder's planner_evaluation.json)."""

    episodes: int
    seed: int = Field(description="First seed; the episodes are seed .. seed+episodes-1.")
    evaluated_at: datetime
    planner_minus_rule: PlannerPaired
    planner_minus_model: PlannerPaired
    model_minus_rule: PlannerPaired


class PlannerReport(BaseModel):
    """What the rollout planner did for this request (null without `planner`)."""

    name: PlannerName
    entry: bool = Field(
        description="Whether some cutter is at 0: only then does the planner choose the plan; "
        "otherwise the model's answer is unchanged."
    )
    chosen: str | None = Field(description="The chosen candidate's family (null: no entry).")
    overrules_rule: bool = Field(description="The chosen plan is not the rule's own.")
    model_replace: list[int] | None = Field(
        description="Cutters the model's own plan replaces at this entry (null: no entry)."
    )
    model_move: list[MoveSpec] | None = Field(
        description="Cutters the model's own plan moves at this entry (null: no entry)."
    )
    candidates: list[PlannerCandidate] = Field(description="Every candidate (empty: no entry).")
    replace: list[int] | None = Field(
        default=None,
        description="Cutters the planner's plan replaces: the chosen candidate's, less those it "
        "moves or hands to moved cutters where the planner narrows spans (null: no entry, or "
        "an answer stored before this field).",
    )
    move: list[MoveSpec] | None = Field(
        default=None,
        description="Cutters the planner's plan moves inward, each onto one of the chosen "
        "candidate's inner renewals, so that the entry's span is narrower (settings' "
        "narrow_span; empty where it moves none; null: no entry, or an answer stored before "
        "this field).",
    )
    narrowed: bool = Field(
        default=False,
        description="The planner's plan narrows the chosen candidate's span by moves.",
    )
    settings: dict[str, float | int | str | list[float]] = Field(
        description="futures, horizon, seed, terminal_price, margin_se, the rule it continues "
        "with and the candidate families' horizons and levels."
    )
    strokes_left: int | None = Field(
        description="The request's strokes left to the end of the drive, as the planner read "
        "it (null: the drive goes on)."
    )
    seconds: float = Field(description="Time the planner took for this state.")
    held_out: PlannerHeldOut | None = Field(
        description="How this planner did with this model on held-out episodes, paired per "
        "seed; null where it was not measured with this model, site, rule and settings (then "
        "every entry answer warns so). Where it lost to the rule on average, the rule's plan "
        "is advised at entries where the two differ."
    )


class Baseline(PlanScore):
    policy: str = Field(description="The rule-based policy that made this plan.")


class Recommendation(BaseModel):
    recommendation_id: str
    created_at: datetime
    model: ModelRef
    replace: list[int] = Field(description="Cutters the model says to replace.")
    move: list[MoveSpec] = Field(description="Cutters the model says to move inward.")
    enter_cutterhead: bool
    cutter_life_after: list[float]
    estimated_reward: float
    do_nothing_reward: float
    q_value: float | None = Field(
        description="The critic's estimate of the discounted return; null without a critic."
    )
    good_cutters_after: int
    bearing_failure: bool
    cutters_changed: int = Field(description="As in the baseline (PlanScore).")
    downtime_minutes: float | None = Field(description="As in the baseline (PlanScore).")
    cutter_cost: float | None = Field(description="As in the baseline (PlanScore).")
    warnings: list[str] = Field(
        description="Safety findings on the model's plan, and a note when the rule's plan "
        "scores better on this state."
    )
    values: PlanValues | None = Field(
        description="The critic's values of the model's plan, the rule's plan and no plan; null "
        "for a model without a trained critic for its actor."
    )
    recommended_source: RecommendedSource = Field(
        description="Which plan the service advises: 'model' or 'baseline' (the rule's plan, "
        "when the model's is unsafe, when the model scored below this rule on held-out "
        "episodes, when the critic values the rule's plan above the model's by more than the "
        "model's value_margin, or, for a model without values, when the rule's plan scores "
        "more on this stroke and no held-out evaluation shows the model beating the rule); "
        "'planner' with `\"planner\": \"rollout\"` at an entry state, where the plan is the "
        "rollout planner's."
    )
    baseline: Baseline
    tbm_id: str | None
    stroke: int | None
    planner: PlannerReport | None = Field(
        None, description="The rollout planner's report, for a request with `planner`."
    )


class Evaluation(PlanScore):
    do_nothing_reward: float
    model: ModelRef | None = Field(description="Whose site settings scored it (null: defaults).")


class FeedbackCreate(_Body):
    # The pairing of decision and performed, stated for clients (JSON Schema can say it);
    # ``_performed_matches_decision`` enforces it.
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "anyOf": [
                {
                    "properties": {
                        "decision": {"enum": ["accepted", "rejected"]},
                        "performed": {"type": "null"},
                    }
                },
                {
                    "properties": {
                        "decision": {"const": "modified"},
                        "performed": {"type": "object"},
                    },
                    "required": ["performed"],
                },
            ]
        },
    )

    recommendation_id: RecommendationId
    decision: Decision
    performed: PlanSpec | None = Field(
        None,
        validate_default=True,
        description="What was done instead; required when decision is 'modified', not allowed "
        "otherwise.",
    )
    operator: OperatorName | None = None
    comment: str | None = Field(None, max_length=MAX_TEXT, pattern=NO_NUL)
    corrects: Annotated[int, Field(ge=1, le=2**31 - 1), Number] | None = Field(
        None,
        description="The id of the recommendation's current decision that this one corrects. "
        "A recommendation has one decision; a second without `corrects` is a 409. Both stay in "
        "the history; the correction is the current one.",
    )

    # A field validator (not a model validator) so that the error names ``performed``.
    @field_validator("performed")
    @classmethod
    def _performed_matches_decision(
        cls, performed: PlanSpec | None, info: ValidationInfo
    ) -> PlanSpec | None:
        decision = info.data.get("decision")
        if decision == "modified" and performed is None:
            raise ValueError("performed is required when decision is 'modified'")
        if decision in ("accepted", "rejected") and performed is not None:
            raise ValueError("performed is only allowed when decision is 'modified'")
        return performed


class FeedbackRead(BaseModel):
    id: int
    recommendation_id: str
    decision: Decision
    performed: PlanSpec | None
    operator: str | None
    comment: str | None
    created_at: datetime
    tbm_id: str | None
    model_id: str
    corrects: int | None = Field(description="The earlier decision this one supersedes.")


class FeedbackPage(BaseModel):
    items: list[FeedbackRead]
    total: int
    limit: int
    offset: int


class ModelInfo(BaseModel):
    id: str
    algorithm: str
    n_cutters: int
    active: bool
    manifest: dict[str, Any]


class ModelList(BaseModel):
    active_model: str | None
    models: list[ModelInfo]
    errors: dict[str, str] = Field(description="Checkpoint folders that failed to load, and why.")


class TbmSummary(BaseModel):
    tbm_id: str
    recommendations: int
    last_at: datetime
    last_stroke: int | None


class FeedbackBrief(BaseModel):
    id: int
    decision: str
    performed: dict[str, Any] | None
    operator: str | None
    comment: str | None
    created_at: datetime
    corrects: int | None = Field(None, description="The earlier decision this one supersedes.")


class RecommendationRecord(BaseModel):
    """A stored recommendation as the page shows it, with the feedback given on it."""

    recommendation_id: str
    created_at: datetime
    tbm_id: str | None
    stroke: int | None
    model_id: str
    algorithm: str
    cutter_life: list[float]
    blocky_broken: list[int]
    replace: list[int]
    move: list[dict[str, int]] = Field(description='Moves as {"from": i, "to": j}.')
    estimated_reward: float
    do_nothing_reward: float
    q_value: float | None
    baseline: dict[str, Any]
    warnings: list[str]
    planner: dict[str, Any] | None = Field(
        None,
        description="The rollout planner's report as the answer gave it (Recommendation's "
        "`planner`); null for a request without the option, or one stored before the service "
        "kept its answers.",
    )
    feedback: list[FeedbackBrief]


class LifePoint(BaseModel):
    recommendation_id: str
    created_at: datetime
    stroke: int | None
    cutter_life: list[float]


class LifeSeries(BaseModel):
    tbm_id: str
    n_cutters: int
    points: list[LifePoint] = Field(description="Oldest first.")


class Health(BaseModel):
    status: Literal["ok"]


class Readiness(BaseModel):
    ready: bool
    model_loaded: bool
    active_model: str | None
    database: bool
    detail: list[str]


class ErrorMessage(BaseModel):
    detail: str


class StrokeConflict(BaseModel):
    """409 of ``POST /recommend``: the key is stored with another body, or the stroke is below
    the machine's latest."""

    detail: str
    tbm_id: str
    stroke: int = Field(description="The stroke the request sent.")
    recommendation_id: str = Field(
        description="The stored recommendation it collides with: the one of this key, or of the "
        "machine's latest stroke."
    )
    latest_stroke: int = Field(description="The machine's latest stored stroke.")


class DecisionConflict(BaseModel):
    """409 of ``POST /feedback``: the recommendation has a decision that the request does not
    correct."""

    detail: str
    current: FeedbackRead = Field(description="The recommendation's current decision.")
