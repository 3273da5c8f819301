"""``POST /recommend`` (the model's plan, stored) and ``POST /evaluate`` (what-if, not stored)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict

import numpy as np
from fastapi import APIRouter, HTTPException, status
from starlette.concurrency import run_in_threadpool

from app.api.deps import RecommendAccess, RecommendServicesDep, RegistryDep
from app.api.errors import responses, validation_error
from app.db import crud
from app.db.models import new_recommendation_id, utc_now
from app.db.session import Database
from app.schemas import (
    Baseline,
    EvaluateRequest,
    Evaluation,
    ModelRef,
    PlanValues,
    Recommendation,
    RecommendRequest,
)
from app.services.advisor import ScoredPlan, score_plan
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


def _read_previous(database: Database, tbm_id: str, n_cutters: int) -> np.ndarray | None:
    with database.single_read() as conn:
        return crud.previous_life_after(conn, tbm_id, n_cutters)


async def _previous_state(database: Database, tbm_id: str, n_cutters: int) -> np.ndarray | None:
    # The route runs on the event loop (see deps.py). A SQLite read is a local sub-millisecond
    # query, done in place; a server database answers over the network, so a worker thread
    # waits for it instead of the loop.
    if database.backend == "sqlite":
        return _read_previous(database, tbm_id, n_cutters)
    return await run_in_threadpool(_read_previous, database, tbm_id, n_cutters)


@router.post(
    "/recommend",
    response_model=Recommendation,
    summary="The active (or named) model's plan for a cutterhead state, stored",
    dependencies=[RecommendAccess],
    responses=responses(404, 503),
)
async def recommend(body: RecommendRequest, services: RecommendServicesDep) -> Recommendation:
    advisor = services.advisor
    checkpoint = resolve_model(services.registry, body.model, body.tbm_id)
    life = check_cutters(
        body.cutter_life,
        body.blocky_broken,
        checkpoint.n_cutters,
        f"model {checkpoint.model_id}",
        services.registry,
    )
    previous = None
    # The model (wear_last_stroke) or the baseline rule (wear forecast) may read the last
    # stroke's wear, which needs what this machine's cutters looked like after it.
    if body.tbm_id is not None and (
        advisor.uses_history(checkpoint)
        or "wear_last_stroke" in checkpoint.manifest.observation_features
    ):
        previous = await _previous_state(services.database, body.tbm_id, checkpoint.n_cutters)
    advice = advisor.advise(checkpoint, life, body.blocky_broken, previous)
    q_value = advice.q_value
    warnings = list(advice.warnings)
    if q_value is not None and not math.isfinite(q_value):
        warnings.append("the critic's estimate is not a finite number; left out")
        q_value = None
    scored, base = advice.model_plan, advice.baseline
    model_moves, base_moves = moves_to_json(scored.plan.moves), moves_to_json(base.plan.moves)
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
            "values": None if advice.values is None else asdict(advice.values),
        },
        "warnings": warnings,
        "request": body.model_dump(mode="json"),
    }
    try:
        pending = services.writer.submit(row)
    except Exception as err:  # noqa: BLE001 - not stored means not answered
        raise _not_stored(err) from None
    config = checkpoint.site_config
    fields = _scored_fields(scored, model_moves, config)
    fields["warnings"] = warnings
    # Built while the writer thread commits the row and waits for the disk, not after.
    recommendation = Recommendation(
        recommendation_id=row["id"],
        created_at=row["created_at"],
        model=ModelRef(id=checkpoint.model_id, algorithm=checkpoint.algorithm),
        do_nothing_reward=advice.do_nothing_reward,
        q_value=q_value,
        recommended_source=advice.recommended_source,
        values=None if advice.values is None else PlanValues(**asdict(advice.values)),
        baseline=Baseline(
            policy=advice.baseline_policy, **_scored_fields(base, base_moves, config)
        ),
        tbm_id=body.tbm_id,
        stroke=body.stroke,
        **fields,
    )
    try:
        await services.writer.committed(pending)
    except Exception as err:  # noqa: BLE001 - not stored means not answered
        raise _not_stored(err) from None
    return recommendation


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
