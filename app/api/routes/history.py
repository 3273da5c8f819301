"""Read-only views of what machines sent and what operators did, for the operator page.

The service's own routes answer one request at a time; the page also needs "what did TBM x look
like last time", "what was recommended to it lately and what was done" and "how did each
cutter's life develop over the strokes". Nothing here writes.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status
from pydantic import BaseModel, Field
from sqlalchemy import func, select
from sqlalchemy.orm import Session, selectinload

from app.api.deps import DatabaseDep
from app.api.errors import responses
from app.db.models import Recommendation
from app.schemas import NoNul

router = APIRouter(prefix="/history", tags=["history"])

MAX_RECOMMENDATIONS = 200
MAX_LIFE_POINTS = 1000
MAX_TBMS = 200

TbmQuery = Annotated[
    str, Query(min_length=1, max_length=128, description="Which machine."), NoNul
]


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


def record_of(row: Recommendation) -> RecommendationRecord:
    return RecommendationRecord(
        recommendation_id=row.id,
        created_at=row.created_at,
        tbm_id=row.tbm_id,
        stroke=row.stroke,
        model_id=row.model_id,
        algorithm=row.algorithm,
        cutter_life=list(row.cutter_life),
        blocky_broken=list(row.blocky_broken),
        replace=list(row.replace),
        move=list(row.move),
        estimated_reward=row.estimated_reward,
        do_nothing_reward=row.do_nothing_reward,
        q_value=row.q_value,
        baseline=dict(row.baseline),
        warnings=list(row.warnings),
        feedback=[
            FeedbackBrief(
                id=f.id,
                decision=f.decision,
                performed=f.performed,
                operator=f.operator,
                comment=f.comment,
                created_at=f.created_at,
            )
            for f in row.feedback
        ],
    )


def tbm_summaries(session: Session, limit: int = MAX_TBMS) -> list[TbmSummary]:
    """Machines that sent states, the most recently active first."""
    last_at = func.max(Recommendation.created_at)
    rows = session.execute(
        select(Recommendation.tbm_id, func.count(Recommendation.id), last_at)
        .where(Recommendation.tbm_id.is_not(None))
        .group_by(Recommendation.tbm_id)
        .order_by(last_at.desc())
        .limit(limit)
    ).all()
    summaries = []
    for tbm_id, count, _ in rows:
        latest = latest_recommendation(session, tbm_id)
        assert latest is not None  # the machine has rows: the group above counted them
        summaries.append(
            TbmSummary(
                tbm_id=tbm_id,
                recommendations=int(count),
                # The ORM type turns SQLite's naive timestamp into UTC; the aggregate does not.
                last_at=latest.created_at,
                last_stroke=latest.stroke,
            )
        )
    return summaries


def recent_recommendations(
    session: Session, tbm_id: str | None, limit: int, *, untagged: bool = False
) -> list[RecommendationRecord]:
    """Newest first: of one machine, of those sent without a machine (``untagged``), or all."""
    stmt = select(Recommendation).options(selectinload(Recommendation.feedback))
    if tbm_id is not None:
        stmt = stmt.where(Recommendation.tbm_id == tbm_id)
    elif untagged:
        stmt = stmt.where(Recommendation.tbm_id.is_(None))
    stmt = stmt.order_by(Recommendation.created_at.desc(), Recommendation.id).limit(limit)
    return [record_of(row) for row in session.scalars(stmt)]


def latest_recommendation(session: Session, tbm_id: str) -> Recommendation | None:
    return session.scalars(
        select(Recommendation)
        .options(selectinload(Recommendation.feedback))
        .where(Recommendation.tbm_id == tbm_id)
        .order_by(Recommendation.created_at.desc())
        .limit(1)
    ).first()


def life_series(session: Session, tbm_id: str, limit: int) -> LifeSeries | None:
    """The last ``limit`` states the machine sent, oldest first.

    Only states as long as the newest one are kept: a machine whose cutterhead was re-modelled
    with another cutter count would otherwise mix positions that are not the same cutter.
    """
    rows = list(
        session.execute(
            select(
                Recommendation.id,
                Recommendation.created_at,
                Recommendation.stroke,
                Recommendation.cutter_life,
            )
            .where(Recommendation.tbm_id == tbm_id)
            .order_by(Recommendation.created_at.desc())
            .limit(limit)
        )
    )
    if not rows:
        return None
    n = len(rows[0].cutter_life)
    points = [
        LifePoint(recommendation_id=rec_id, created_at=created_at, stroke=stroke, cutter_life=life)
        for rec_id, created_at, stroke, life in reversed(rows)
        if len(life) == n
    ]
    return LifeSeries(tbm_id=tbm_id, n_cutters=n, points=points)


@router.get("/tbms", response_model=list[TbmSummary], summary="Machines that sent states")
def list_tbms(database: DatabaseDep) -> list[TbmSummary]:
    with database.reading() as session:
        return tbm_summaries(session)


@router.get(
    "/recommendations",
    response_model=list[RecommendationRecord],
    summary="Recent recommendations, newest first, with their feedback",
)
def list_recommendations(
    database: DatabaseDep,
    tbm_id: Annotated[str | None, Query(min_length=1, max_length=128), NoNul] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_RECOMMENDATIONS)] = 20,
) -> list[RecommendationRecord]:
    with database.reading() as session:
        return recent_recommendations(session, tbm_id, limit)


@router.get(
    "/latest",
    response_model=RecommendationRecord,
    summary="The last state a machine sent (through POST /recommend) and what was advised",
    responses=responses(404),
)
def latest(database: DatabaseDep, tbm_id: TbmQuery) -> RecommendationRecord:
    with database.reading() as session:
        row = latest_recommendation(session, tbm_id)
        if row is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, detail=f"TBM {tbm_id!r} has sent no state yet"
            )
        return record_of(row)


@router.get(
    "/life",
    response_model=LifeSeries,
    summary="Life of every cutter position over the machine's last strokes",
    responses=responses(404),
)
def life(
    database: DatabaseDep,
    tbm_id: TbmQuery,
    limit: Annotated[int, Query(ge=1, le=MAX_LIFE_POINTS)] = 200,
) -> LifeSeries:
    with database.reading() as session:
        series = life_series(session, tbm_id, limit)
    if series is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"TBM {tbm_id!r} has sent no state yet"
        )
    return series
