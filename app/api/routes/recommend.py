"""``POST /recommend`` (the model's plan, stored) and ``POST /evaluate`` (what-if, not stored)."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from fastapi import APIRouter, HTTPException, status
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import RecommendServicesDep, RegistryDep
from app.api.errors import ConflictError, conflict_response, responses, validation_error
from app.db import crud
from app.db.models import new_recommendation_id, utc_now
from app.db.session import Database, JsonText
from app.db.writer import StrokeTakenError
from app.schemas import (
    Baseline,
    EvaluateRequest,
    Evaluation,
    ModelRef,
    PlanValues,
    Recommendation,
    RecommendRequest,
    StrokeConflict,
)
from app.services.advisor import ScoredPlan, score_plan
from app.services.planner import (
    PlannerUnavailableError,
    planned_advice,
    planner_for,
    report_of,
)
from app.services.registry import ModelRegistry, NoActiveModelError, UnknownModelError
from tbmsim.actions import Plan, PlanError, moves_to_json
from tbmsim.checkpoint import Checkpoint
from tbmsim.config import SiteConfig

router = APIRouter(tags=["recommend"])


def resolve_model(
    registry: ModelRegistry, model_id: str | None, tbm_id: str | None = None
) -> Checkpoint:
    try:
        return registry.get(model_id, tbm_id)
    except UnknownModelError as err:
        loaded = ", ".join(sorted(registry.current.models)) or "none"
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"{err}; loaded models: {loaded}"
        ) from None
    except NoActiveModelError:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            detail="no active model is loaded; name one in 'model' or see GET /models",
        ) from None


def served_counts(registry: ModelRegistry) -> str:
    """The cutter counts the loaded models serve, for a 422: '41 (critic-plan-0), 47 (...)'."""
    counts = registry.current.cutter_counts()
    return "; ".join(f"{n} ({', '.join(ids)})" for n, ids in counts.items()) or "none"


def check_cutters(
    life: Sequence[float],
    blocky_broken: Sequence[int],
    n_cutters: int,
    whose: str,
    registry: ModelRegistry | None = None,
) -> np.ndarray:
    if len(life) != n_cutters:
        served = (
            ""
            if registry is None
            else f"; the loaded models serve {served_counts(registry)} cutters: name one in "
            "'model' or map the tbm_id in TBM_FLEET"
        )
        raise validation_error(
            ("body", "cutter_life"),
            f"expected {n_cutters} values ({whose} has {n_cutters} cutters), got {len(life)}"
            f"{served}",
            "length_mismatch",
        )
    for k, i in enumerate(blocky_broken):
        if i >= n_cutters:
            raise validation_error(
                ("body", "blocky_broken", k),
                f"cutter index {i} is outside 0..{n_cutters - 1}",
                "cutter_index",
            )
    return np.asarray(life, dtype=np.float64)


def _scored_fields(
    scored: ScoredPlan, moves: list[dict[str, int]], config: SiteConfig
) -> dict[str, object]:
    changed = len(scored.plan.replace) + len(scored.plan.moves)
    downtime = None
    if config.entry_minutes is not None and config.cutter_change_minutes is not None:
        downtime = (
            config.entry_minutes + changed * config.cutter_change_minutes if scored.enters else 0.0
        )
    return {
        "cutters_changed": changed,
        "downtime_minutes": downtime,
        "cutter_cost": None if config.cutter_price is None else changed * config.cutter_price,
        "replace": list(scored.plan.replace),
        "move": moves,
        "enter_cutterhead": scored.enters,
        "cutter_life_after": scored.state_after.tolist(),
        "estimated_reward": scored.reward,
        "good_cutters_after": scored.good_after,
        "bearing_failure": scored.bearing_failure,
        "warnings": scored.warnings,
    }


def _read_previous(
    database: Database, tbm_id: str, n_cutters: int, follows: int | None = None
) -> np.ndarray | None:
    return crud.previous_life_after(database, tbm_id, n_cutters, follows)


async def _previous_state(
    database: Database, tbm_id: str, n_cutters: int, follows: int | None = None
) -> np.ndarray | None:
    # The route runs on the event loop (see deps.py). A SQLite read is a local sub-millisecond
    # query, done in place; a server database answers over the network, so a worker thread
    # waits for it instead of the loop.
    if database.backend == "sqlite":
        return _read_previous(database, tbm_id, n_cutters, follows)
    return await run_in_threadpool(_read_previous, database, tbm_id, n_cutters, follows)


# Set on a retry's answer: the stored recommendation, sent again (nothing new was stored).
REPLAY_HEADER = "Idempotent-Replayed"
LEDGER_DOC = 'docs/service.md, "The stroke ledger"'


def _stale(tbm_id: str, stroke: int, latest: int, latest_id: str) -> ConflictError:
    return ConflictError(
        StrokeConflict(
            detail=f"stroke {stroke} of {tbm_id!r} is below the machine's latest stroke {latest} "
            f"(recommendation {latest_id}); the strokes of one tbm_id never go back: a new "
            f"drive or a reset stroke counter starts under a new tbm_id ({LEDGER_DOC})",
            tbm_id=tbm_id,
            stroke=stroke,
            recommendation_id=latest_id,
            latest_stroke=latest,
        )
    )


def _replay_or_conflict(
    stored: crud.StoredStroke, request: dict[str, Any], tbm_id: str, latest: int
) -> Response:
    stroke = int(stored.stroke or 0)
    if stored.request == request and stored.answer is not None:
        return JSONResponse(stored.answer, headers={REPLAY_HEADER: "true"})
    if stored.request == request:
        why = "was stored before the service kept its answers and cannot be sent again"
    else:
        why = (
            "was answered for a different body; a retry sends the same body, the next stroke "
            "the next number"
        )
    raise ConflictError(
        StrokeConflict(
            detail=f"stroke {stroke} of {tbm_id!r} is stored as recommendation "
            f"{stored.recommendation_id}, which {why} ({LEDGER_DOC})",
            tbm_id=tbm_id,
            stroke=stroke,
            recommendation_id=stored.recommendation_id,
            latest_stroke=latest,
        )
    )


def _read_ledger(
    database: Database, tbm_id: str, stroke: int, request: dict[str, Any]
) -> Response | None:
    """The stored answer for a retry, a 409 for a different body or a stale stroke, or None:
    a new stroke, to be advised."""
    position = crud.ledger_position(database, tbm_id, stroke)
    if position.stored_id is None and (
        position.latest_stroke is None or stroke > position.latest_stroke
    ):
        return None
    latest = int(position.latest_stroke or 0)
    with database.single_read() as conn:
        if position.stored_id is not None:
            stored = crud.stored_stroke(conn, tbm_id, stroke)
            if stored is not None:
                return _replay_or_conflict(stored, request, tbm_id, latest)
            return None  # pragma: no cover - a stored row is never deleted
        newest = crud.stored_stroke(conn, tbm_id, latest)
    raise _stale(tbm_id, stroke, latest, newest.recommendation_id if newest else "?")


async def _ledger(
    database: Database, tbm_id: str, stroke: int, request: dict[str, Any]
) -> Response | None:
    # As for the previous state (below): SQLite in place, a server database from a thread.
    if database.backend == "sqlite":
        return _read_ledger(database, tbm_id, stroke, request)
    return await run_in_threadpool(_read_ledger, database, tbm_id, stroke, request)


@router.post(
    "/recommend",
    response_model=Recommendation,
    summary="The active (or named) model's plan for a cutterhead state, stored",
    responses={
        200: {
            "description": "The recommendation, stored; for a retry of a stored (tbm_id, "
            "stroke) with the same body, the answer stored then (nothing new is stored).",
            "headers": {
                REPLAY_HEADER: {
                    "description": "Present, 'true', when the answer is a retry's stored one.",
                    "schema": {"type": "string", "enum": ["true"]},
                }
            },
        },
        **responses(404, 503),
        **conflict_response(
            StrokeConflict,
            "The (tbm_id, stroke) is stored with a different body, or the stroke is below the "
            "machine's latest. A retry with the same body gets the stored answer (200, header "
            f"{REPLAY_HEADER}: true).",
        ),
    },
)
async def recommend(body: RecommendRequest, services: RecommendServicesDep) -> Any:
    advisor = services.advisor
    request = body.model_dump(mode="json")
    for optional in ("planner", "strokes_left"):
        if request.get(optional) is None:
            # Stored as before the option existed, so a retry of an older stroke still matches.
            del request[optional]
    keyed = body.tbm_id is not None and body.stroke is not None
    # Before the model is resolved: a retry gets its stored answer even when the models served
    # have changed since.
    if keyed:
        assert body.tbm_id is not None and body.stroke is not None
        stored = await _ledger(services.database, body.tbm_id, body.stroke, request)
        if stored is not None:
            return stored
    checkpoint = resolve_model(services.registry, body.model, body.tbm_id)
    life = check_cutters(
        body.cutter_life,
        body.blocky_broken,
        checkpoint.n_cutters,
        f"model {checkpoint.model_id}",
        services.registry,
    )
    planner = None
    if body.planner is not None:
        try:
            planner = planner_for(advisor, checkpoint)
        except PlannerUnavailableError as err:
            raise validation_error(("body", "planner"), str(err), "planner_unavailable") from None
    previous = None
    # The model (wear_last_stroke) or the baseline rule (wear forecast) may read the last
    # stroke's wear, which needs what this machine's cutters looked like after it.
    if body.tbm_id is not None and (
        advisor.uses_history(checkpoint)
        or "wear_last_stroke" in checkpoint.manifest.observation_features
    ):
        previous = await _previous_state(services.database, body.tbm_id, checkpoint.n_cutters)
    advice = advisor.advise(checkpoint, life, body.blocky_broken, previous)
    planned = None
    ground_previous = None
    if (
        planner is not None
        and planner.ground
        and body.tbm_id is not None
        and body.stroke is not None
        and life.min() <= 0.0
    ):
        # The planner reads the ground being bored from the last stroke's wear (docs/service.md,
        # "The planner"): only the stroke just before will do. The model and the rule get what
        # they got without it.
        ground_previous = await _previous_state(
            services.database, body.tbm_id, checkpoint.n_cutters, follows=body.stroke
        )
    if planner is not None:
        # docs/service.md, "The planner": at an entry state the planner's plan is the answer's
        # (its rollouts run in a worker thread, off the event loop); elsewhere nothing changes.
        plan_it = functools.partial(
            planned_advice,
            advisor,
            checkpoint,
            planner,
            advice,
            life,
            body.blocky_broken,
            previous,
            ground_previous,
            body.strokes_left,
        )
        advice, planned = plan_it() if life.min() > 0.0 else await run_in_threadpool(plan_it)
    q_value = advice.q_value
    warnings = list(advice.warnings)
    if q_value is not None and not math.isfinite(q_value):
        warnings.append("the critic's estimate is not a finite number; left out")
        q_value = None
    scored, base = advice.model_plan, advice.baseline
    model_moves, base_moves = moves_to_json(scored.plan.moves), moves_to_json(base.plan.moves)
    # The dataclass's own fields (all floats): dataclasses.asdict would deep-copy each, twice
    # per request.
    values = None if advice.values is None else dict(vars(advice.values))
    row = {
        "id": new_recommendation_id(),
        "created_at": utc_now(),
        "tbm_id": body.tbm_id,
        "stroke": body.stroke,
        "model_id": checkpoint.model_id,
        "algorithm": checkpoint.algorithm,
        "cutter_life": [float(v) for v in body.cutter_life],
        "blocky_broken": list(body.blocky_broken),
        "replace": list(scored.plan.replace),
        "move": model_moves,
        "estimated_reward": scored.reward,
        "do_nothing_reward": advice.do_nothing_reward,
        "q_value": q_value,
        "baseline": {
            "policy": advice.baseline_policy,
            "replace": list(base.plan.replace),
            "move": base_moves,
            "estimated_reward": base.reward,
            "warnings": base.warnings,
            "recommended_source": advice.recommended_source,
            # Kept beside the choice they made (a JSON column: no migration).
            "values": values,
        },
        "warnings": warnings,
        "request": request,
        "penetration": body.penetration,
        "thrust": body.thrust,
    }
    config = checkpoint.site_config
    fields = _scored_fields(scored, model_moves, config)
    fields["warnings"] = warnings
    recommendation = Recommendation(
        recommendation_id=row["id"],
        created_at=row["created_at"],
        model=ModelRef(id=checkpoint.model_id, algorithm=checkpoint.algorithm),
        do_nothing_reward=advice.do_nothing_reward,
        q_value=q_value,
        recommended_source=advice.recommended_source,
        values=None if values is None else PlanValues(**values),
        baseline=Baseline(
            policy=advice.baseline_policy, **_scored_fields(base, base_moves, config)
        ),
        tbm_id=body.tbm_id,
        stroke=body.stroke,
        planner=None if planned is None else report_of(planned),
        **fields,
    )
    # Encoded once, as FastAPI would encode the response model: the same bytes are the answer
    # sent and the stored one (so that a retry gets exactly this answer back), and FastAPI
    # neither validates nor encodes the returned Response again.
    answer = Recommendation.__pydantic_serializer__.to_json(recommendation, by_alias=True)
    row["answer"] = JsonText(answer.decode())
    try:
        pending = services.writer.submit(row)
        await services.writer.committed(pending)
    except StrokeTakenError:
        # A concurrent request (another client's retry, another worker) stored this key first.
        assert body.tbm_id is not None and body.stroke is not None
        stored = await _ledger(services.database, body.tbm_id, body.stroke, request)
        if stored is None:  # pragma: no cover - the key was there a moment ago
            raise _not_stored(RuntimeError("the key vanished")) from None
        return stored
    except Exception as err:  # noqa: BLE001 - not stored means not answered
        raise _not_stored(err) from None
    return Response(answer, media_type="application/json")


def _not_stored(err: Exception) -> HTTPException:
    return HTTPException(
        status.HTTP_503_SERVICE_UNAVAILABLE,
        detail=f"the recommendation could not be stored ({type(err).__name__}); try again",
    )


@router.post(
    "/evaluate",
    response_model=Evaluation,
    summary="Score the operator's own plan on a state (what-if; nothing is stored)",
    responses=responses(404),
)
async def evaluate(body: EvaluateRequest, registry: RegistryDep) -> Evaluation:
    config: SiteConfig
    model: ModelRef | None = None
    if body.model is not None or registry.current.active is not None:
        checkpoint = resolve_model(registry, body.model)
        config = checkpoint.site_config
        model = ModelRef(id=checkpoint.model_id, algorithm=checkpoint.algorithm)
        whose = f"model {checkpoint.model_id}"
    else:
        config = SiteConfig()
        whose = "the default site"
    life = check_cutters(
        body.cutter_life, body.blocky_broken, config.n_cutters, whose,
        registry if model is not None else None,
    )
    plan = body.to_plan()
    try:
        plan.validate(config.n_cutters)
    except PlanError as err:
        raise validation_error(("body", *err.field.split(".")), err.rule, "plan_rule") from None
    scored = score_plan(life, plan, body.blocky_broken, config)
    do_nothing = score_plan(life, Plan(), body.blocky_broken, config)
    return Evaluation(
        model=model,
        do_nothing_reward=do_nothing.reward,
        **_scored_fields(scored, moves_to_json(scored.plan.moves), config),
    )
