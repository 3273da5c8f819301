"""Read-only views of what machines sent and what operators did, for the operator page.

The service's own routes answer one request at a time; the page also needs "what did TBM x look
like last time", "what was recommended to it lately and what was done" and "how did each
cutter's life develop over the strokes". Nothing here writes; the queries are in
``app.db.crud`` and their bodies in ``app.schemas``, which the pages use too.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, status

from app.api.deps import DatabaseDep, ReadAccess
from app.api.errors import responses
from app.db import crud
from app.schemas import NO_NUL, LifeSeries, RecommendationRecord, TbmSummary

router = APIRouter(prefix="/history", tags=["history"])

MAX_RECOMMENDATIONS = 200
MAX_LIFE_POINTS = 1000

TbmQuery = Annotated[
    str, Query(min_length=1, max_length=128, pattern=NO_NUL, description="Which machine.")
]


@router.get("/tbms", response_model=list[TbmSummary], summary="Machines that sent states")
def list_tbms(database: DatabaseDep) -> list[TbmSummary]:
    with database.reading() as session:
        return crud.tbm_summaries(session)


@router.get(
    "/recommendations",
    response_model=list[RecommendationRecord],
    summary="Recent recommendations, newest first, with their feedback",
    # Their feedback holds operators' names and comments.
    dependencies=[ReadAccess],
)
def list_recommendations(
    database: DatabaseDep,
    tbm_id: Annotated[str | None, Query(min_length=1, max_length=128, pattern=NO_NUL)] = None,
    limit: Annotated[int, Query(ge=1, le=MAX_RECOMMENDATIONS)] = 20,
) -> list[RecommendationRecord]:
    with database.reading() as session:
        return crud.recent_recommendations(session, tbm_id, limit)


@router.get(
    "/latest",
    response_model=RecommendationRecord,
    summary="The last state a machine sent (through POST /recommend) and what was advised",
    # With the feedback given on it: operators' names and comments.
    dependencies=[ReadAccess],
    responses=responses(404),
)
def latest(database: DatabaseDep, tbm_id: TbmQuery) -> RecommendationRecord:
    with database.reading() as session:
        row = crud.latest_recommendation(session, tbm_id)
        if row is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, detail=f"TBM {tbm_id!r} has sent no state yet"
            )
        return crud.record_of(row)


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
        series = crud.life_series(session, tbm_id, limit)
    if series is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"TBM {tbm_id!r} has sent no state yet"
        )
    return series
