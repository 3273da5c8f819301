"""The per-request planner of ``POST /recommend`` (``"planner": "rollout"``).

Where no cutter is at 0 the request takes the normal path: the advisor's answer is returned as
it is, with a one-line report saying there was nothing to plan. At an entry state the rollout
planner (:class:`tbmsim.planner.RolloutPlanner`, over the model's site and the rule the model is
compared with) chooses among the entry's candidate plans by sampled futures, and its plan
becomes the answer's plan (``recommended_source`` ``"planner"``), scored like any plan; the
model's own plan, the rule's plan and the critic's values stay in the answer. The plan is a
pure function of the state, the site and the planner's seed, so a retry or a second service
gives the same one.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from app.services.advisor import Advice, Advisor, PlanValues, score_plan
from tbmsim.actions import Plan, encode, moves_to_json
from tbmsim.checkpoint import Checkpoint, PlannerEvaluation
from tbmsim.planner import PlannerDecision, RolloutPlanner
from tbmsim.policies import UrgencyRule

__all__ = [
    "PlannerUnavailableError",
    "held_out_words",
    "planned_advice",
    "planner_for",
    "planner_held_out",
    "report_of",
    "warm_up_planner",
]


class PlannerUnavailableError(ValueError):
    """The model's baseline rule is not one the planner can continue with (a 422 on
    ``planner``)."""


@dataclass(frozen=True)
class Planned:
    """The planner's part of one answer."""

    entry: bool
    decision: PlannerDecision | None
    model_plan: Plan | None
    seconds: float
    settings: dict
    held_out: PlannerEvaluation | None = None
    strokes_left: int | None = None


def planner_held_out(
    checkpoint: Checkpoint, planner: RolloutPlanner, settings: dict | None = None
) -> PlannerEvaluation | None:
    """The model folder's planner evaluation where it measured this planner with this model:
    the same weights, site, rule and settings (``python -m trainer evaluate-planner``); None
    otherwise, or where it has no interval to judge by. ``settings``: ``planner.describe()``
    when the caller has it already."""
    evaluation = checkpoint.planner_evaluation
    if (
        evaluation is None
        or evaluation.weights_sha256 != checkpoint.manifest.weights_sha256
        or evaluation.site_sha256 != checkpoint.site_sha256
        or evaluation.best_rule != planner.rule.name
        or evaluation.planner != (planner.describe() if settings is None else settings)
        or evaluation.planner_minus_rule.ci95_low is None
    ):
        return None
    return evaluation


def held_out_words(evaluation: PlannerEvaluation, against: str = "rule") -> str:
    """What the planner's held-out evaluation says against the rule (or the ``model``)."""
    if against == "model":
        p, versus = evaluation.planner_minus_model, "the model alone"
    else:
        p = evaluation.planner_minus_rule
        versus = p.versus
    return (
        f"on {evaluation.episodes} held-out episodes the rollout planner with this model scored "
        f"{p.mean:+.2f} [{p.ci95_low:+.2f}, {p.ci95_high:+.2f}] per episode against {versus}"
    )


_LOCK = threading.Lock()
# Per (checkpoint, advisor): the planner over the rule the advisor compares that model with.
# Both objects are held here, so their ids cannot be reused while the entry exists.
_PLANNERS: dict[tuple[int, int], tuple[Checkpoint, Advisor, RolloutPlanner]] = {}


def planner_for(advisor: Advisor, checkpoint: Checkpoint) -> RolloutPlanner:
    """The rollout planner of a served model (built once); PlannerUnavailableError when the
    model's baseline rule is not the urgency rule, which the planner's rollouts continue with."""
    key = (id(checkpoint), id(advisor))
    known = _PLANNERS.get(key)
    if known is not None and known[0] is checkpoint and known[1] is advisor:
        return known[2]
    rule = advisor.baseline_for(checkpoint)
    if not isinstance(rule, UrgencyRule):
        raise PlannerUnavailableError(
            f"the rollout planner continues with the urgency rule; model "
            f"{checkpoint.model_id}'s baseline rule is {rule.name}"
        )
    planner = RolloutPlanner(rule, checkpoint.site_config)
    with _LOCK:
        if len(_PLANNERS) >= 64:
            _PLANNERS.clear()
        _PLANNERS[key] = (checkpoint, advisor, planner)
    return planner


def warm_up_planner() -> None:
    """Compile (or load from numba's cache) the rollout kernel before the first request."""
    from tbmsim.config import SiteConfig
    from tbmsim.policies import UrgencyRule

    config = SiteConfig(cutterhead_diameter=2.0)
    n = config.n_cutters
    rule = UrgencyRule(wear=tuple([1e-3] * n))
    life = np.ones(n)
    life[0] = 0.0
    # A worn cutter beside the broken one: the rule renews both, and renewing the broken one
    # alone is a second candidate, so that the rollouts (and their kernel) run.
    life[1] = 0.01
    decision = RolloutPlanner(rule, config, futures=2, horizon=2).decide(life)
    assert decision is not None and len(decision.candidates) > 1


def planned_advice(
    advisor: Advisor,
    checkpoint: Checkpoint,
    planner: RolloutPlanner,
    advice: Advice,
    life: np.ndarray,
    blocky_broken: Sequence[int],
    previous_after: np.ndarray | None,
    ground_previous: np.ndarray | None = None,
    strokes_left: int | None = None,
) -> tuple[Advice, Planned]:
    """The advisor's ``advice`` with the planner's plan put in at an entry state; unchanged,
    with a report that nothing was planned, elsewhere. ``previous_after``: what the model
    observes of the last stroke (as the advisor got it); ``ground_previous``: the life after the
    stroke just before this one, which a planner with ``ground`` reads the ground from;
    ``strokes_left``: the strokes left to the end of the drive, where the request gives it."""
    settings = planner.describe()
    held_out = planner_held_out(checkpoint, planner, settings)
    if life.min() > 0.0:
        return advice, Planned(False, None, None, 0.0, settings, held_out, strokes_left)
    start = time.perf_counter()
    # The stored life after the last stroke's plan: a planner with ``ground`` reads from its
    # wear the ground being bored (tbmsim.rollout.last_rotations); ignored otherwise.
    decision = planner.decide(
        life, advice.baseline.plan, previous=ground_previous, strokes_left=strokes_left
    )
    assert decision is not None  # a cutter is at 0
    seconds = time.perf_counter() - start
    config = checkpoint.site_config
    model_plan = advice.model_plan.plan
    if (
        held_out is not None
        and held_out.planner_minus_model.mean < 0
        and decision.plan != model_plan
    ):
        # The option is there to do better than the model; where it did worse on whole
        # held-out episodes, the model's own advice (plan, checks, source) stands.
        kept = replace(advice, warnings=[
            *advice.warnings,
            f"{held_out_words(held_out, 'model')}; the model's advice is given, as without "
            f"the planner (its plan: {decision.name})",
        ])
        return kept, Planned(
            True, decision, model_plan, seconds, settings, held_out, strokes_left
        )
    scored = score_plan(life, decision.plan, blocky_broken, config)
    warnings = list(scored.warnings)
    if decision.plan != model_plan:
        warnings.append(
            f"the rollout planner's plan ({decision.name}, {planner.futures} sampled futures of "
            f"{planner.horizon} strokes) is advised over the model's"
        )
    source = "planner"
    if scored.warnings and not advice.baseline.warnings:
        source = "baseline"
        warnings.append("the rule-based plan passes the safety checks that this plan fails")
    if held_out is None:
        warnings.append(
            f"the rollout planner has not been measured with model {checkpoint.model_id} and "
            f"these settings on held-out episodes (python -m trainer evaluate-planner "
            f"{checkpoint.model_id} --write)"
        )
    elif held_out.planner_minus_rule.mean < 0 and decision.plan != advice.baseline.plan:
        # As for the model itself (app.services.advisor): a recommender that lost to the rule
        # on whole held-out episodes does not overrule it.
        source = "baseline"
        warnings.append(
            f"{held_out_words(held_out)}; where their plans differ the rule's is advised"
        )
    observation = checkpoint.observe(life, previous_after)
    values = None
    q_value = None
    if checkpoint.advises_by_value:
        q = checkpoint.plan_values(observation, [decision.plan, advice.baseline.plan, Plan()])
        if q is not None and all(math.isfinite(v) for v in q):
            values = PlanValues(q[0], q[1], q[2], float(checkpoint.manifest.value_margin))
            q_value = values.model
    if values is None:
        q_value = checkpoint.q_value(observation, encode(decision.plan, checkpoint.n_cutters))
    planned = replace(
        advice,
        model_plan=scored,
        q_value=q_value,
        warnings=warnings,
        recommended_source=source,
        values=values,
    )
    return planned, Planned(
        True, decision, model_plan, seconds, settings, held_out, strokes_left
    )


def _held_out_report(evaluation: PlannerEvaluation | None) -> dict | None:
    if evaluation is None:
        return None

    def paired(p) -> dict:
        return {"versus": p.versus, "mean": p.mean, "ci95_low": p.ci95_low,
                "ci95_high": p.ci95_high}

    return {
        "episodes": evaluation.episodes,
        "seed": evaluation.seed,
        "evaluated_at": evaluation.evaluated_at,
        "planner_minus_rule": paired(evaluation.planner_minus_rule),
        "planner_minus_model": paired(evaluation.planner_minus_model),
        "model_minus_rule": paired(evaluation.model_minus_rule),
    }


def report_of(planned: Planned) -> dict:
    """The answer's ``planner`` field."""
    decision = planned.decision
    held_out = _held_out_report(planned.held_out)
    if decision is None:
        return {
            "name": "rollout",
            "entry": False,
            "chosen": None,
            "overrules_rule": False,
            "model_replace": None,
            "model_move": None,
            "candidates": [],
            "replace": None,
            "move": None,
            "narrowed": False,
            "settings": planned.settings,
            "strokes_left": planned.strokes_left,
            "seconds": 0.0,
            "held_out": held_out,
        }
    model_plan = planned.model_plan if planned.model_plan is not None else Plan()
    return {
        "name": "rollout",
        "entry": True,
        "chosen": decision.name,
        "overrules_rule": decision.overrules_rule,
        "model_replace": list(model_plan.replace),
        "model_move": moves_to_json(model_plan.moves),
        "candidates": [
            {
                "name": c.candidate.name,
                "replace": list(c.candidate.plan.replace),
                "advantage": c.advantage,
                "standard_error": c.standard_error,
            }
            for c in decision.candidates
        ],
        "replace": list(decision.plan.replace),
        "move": moves_to_json(decision.plan.moves),
        "narrowed": decision.narrowed,
        "settings": planned.settings,
        "strokes_left": planned.strokes_left,
        "seconds": planned.seconds,
        "held_out": held_out,
    }
