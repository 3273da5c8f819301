"""Operator feedback on recommendations: record, list, export for retraining."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, status
from fastapi.responses import StreamingResponse
from sqlalchemy.exc import IntegrityError

from app.api.deps import DatabaseDep, FeedbackAccess, ReadAccess
from app.api.errors import ConflictError, conflict_response, responses, validation_error
from app.core.logging import note_model
from app.db import crud
from app.db.models import Feedback, Recommendation
from app.db.session import Database
from app.schemas import (
    NO_NUL,
    DateTime,
    Decision,
    DecisionConflict,
    FeedbackCreate,
    FeedbackPage,
    FeedbackRead,
    PlanSpec,
)
from tbmsim.actions import PlanError

router = APIRouter(prefix="/feedback", tags=["feedback"])

MAX_PAGE = 500


def _read(feedback: Feedback, rec: Recommendation) -> FeedbackRead:
    return FeedbackRead(
        id=feedback.id,
        recommendation_id=feedback.recommendation_id,
        decision=feedback.decision,  # type: ignore[arg-type]
        performed=PlanSpec.model_validate(feedback.performed) if feedback.performed else None,
        operator=feedback.operator,
        comment=feedback.comment,
        created_at=feedback.created_at,
        tbm_id=rec.tbm_id,
        model_id=rec.model_id,
        corrects=feedback.corrects,
    )


def _decided(current: Feedback, rec: Recommendation, corrects: int | None) -> ConflictError:
    if corrects is None:
        why = "already has a decision"
    else:
        why = f"has a newer decision than feedback {corrects}"
    return ConflictError(
        DecisionConflict(
            detail=f"recommendation {rec.id} {why}: feedback {current.id}, "
            f"{current.decision}; to change it, send the new decision with "
            f'"corrects": {current.id}',
            current=_read(current, rec),
        )
    )


def _store_decision(database: Database, body: FeedbackCreate) -> FeedbackRead:
    with database.writing() as session:
        # Ids are stored as uuid4 strings in lower case; a UUID is the same in either case.
        rec = session.get(Recommendation, body.recommendation_id.lower())
        if rec is None:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND,
                detail=f"recommendation {body.recommendation_id!r} does not exist",
            )
        note_model(rec.model_id)
        performed = None
        if body.performed is not None:
            plan = body.performed.to_plan()
            try:
                plan.validate(len(rec.cutter_life))
            except PlanError as err:
                raise validation_error(
                    ("body", "performed", *err.field.split(".")), err.rule, "plan_rule"
                ) from None
            performed = body.performed.model_dump(mode="json", by_alias=True)
        if body.corrects is not None:
            corrected = session.get(Feedback, body.corrects)
            if corrected is None or corrected.recommendation_id != rec.id:
                raise validation_error(
                    ("body", "corrects"),
                    f"feedback {body.corrects} is not a decision on recommendation {rec.id}",
                    "corrects_rule",
                )
        current = crud.current_decision(session, rec.id)
        if current is not None and current.id != body.corrects:
            raise _decided(current, rec, body.corrects)
        row = Feedback(
            recommendation_id=rec.id,
            decision=body.decision,
            performed=performed,
            operator=body.operator,
            comment=body.comment,
            corrects=body.corrects,
        )
        session.add(row)
        session.flush()
        return _read(row, rec)


@router.post(
    "",
    response_model=FeedbackRead,
    status_code=status.HTTP_201_CREATED,
    summary="Record what the operator did with a recommendation",
    dependencies=[FeedbackAccess],
    responses={
        **responses(404),
        **conflict_response(
            DecisionConflict,
            "The recommendation has a decision already (or a newer one than `corrects` "
            "names); the body holds it. Send the new decision with `corrects` set to its id.",
        ),
    },
)
def create_feedback(body: FeedbackCreate, database: DatabaseDep) -> FeedbackRead:
    try:
        return _store_decision(database, body)
    except IntegrityError:
        # PostgreSQL: another request stored a decision on this recommendation between our
        # read and our insert (SQLite's write lock serialises both), and the unique indexes
        # refused the second. Answer as if it had come first.
        with database.reading() as session:
            rec = session.get(Recommendation, body.recommendation_id.lower())
            current = None if rec is None else crud.current_decision(session, rec.id)
            if rec is None or current is None:
                raise
            raise _decided(current, rec, body.corrects) from None


Since = Annotated[
    DateTime | None,
    Query(description="Only feedback created at or after this time (RFC 3339, with a zone)."),
]
Until = Annotated[
    DateTime | None,
    Query(description="Only feedback created before this time (RFC 3339, with a zone)."),
]
ShortText = Annotated[str | None, Query(max_length=200, pattern=NO_NUL)]


def _filter(
    recommendation_id: str | None,
    decision: str | None,
    tbm_id: str | None,
    model_id: str | None,
    operator: str | None,
    since: datetime | None,
    until: datetime | None,
) -> crud.FeedbackFilter:
    # ``DateTime`` takes only RFC 3339 with a zone: no naive time reaches the query.
    return crud.FeedbackFilter(
        recommendation_id=recommendation_id,
        decision=decision,
        tbm_id=tbm_id,
        model_id=model_id,
        operator=operator,
        since=since,
        until=until,
    )


@router.get(
    "",
    response_model=FeedbackPage,
    summary="List feedback, oldest first, with filters",
    dependencies=[ReadAccess],
)
def list_feedback(
    database: DatabaseDep,
    recommendation_id: ShortText = None,
    decision: Decision | None = None,
    tbm_id: ShortText = None,
    model_id: ShortText = None,
    operator: ShortText = None,
    since: Since = None,
    until: Until = None,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE)] = 50,
    offset: Annotated[int, Query(ge=0, le=10**9)] = 0,
) -> FeedbackPage:
    where = _filter(recommendation_id, decision, tbm_id, model_id, operator, since, until)
    with database.reading() as session:
        rows, total = crud.list_feedback(session, where, limit, offset)
        items = [_read(f, r) for f, r in rows]
    return FeedbackPage(items=items, total=total, limit=limit, offset=offset)


EXPORT_MEDIA = {"csv": "text/csv; charset=utf-8", "jsonl": "application/x-ndjson"}


def _export_lines(
    database: Database, where: crud.FeedbackFilter, fmt: Literal["csv", "jsonl"]
) -> Iterator[str]:
    with database.reading() as session:
        if fmt == "csv":
            buffer = io.StringIO()
            writer = csv.DictWriter(buffer, fieldnames=crud.EXPORT_COLUMNS, lineterminator="\n")
            writer.writeheader()
            for feedback, rec in crud.iter_feedback(session, where):
                row = crud.export_row(feedback, rec)
                # Lists go into one CSV cell each, as JSON.
                writer.writerow(
                    {
                        k: json.dumps(v) if isinstance(v, list | dict) else v
                        for k, v in row.items()
                    }
                )
                if buffer.tell() > 1 << 16:
                    yield buffer.getvalue()
                    buffer.seek(0)
                    buffer.truncate()
            yield buffer.getvalue()
        else:
            for feedback, rec in crud.iter_feedback(session, where):
                yield json.dumps(crud.export_row(feedback, rec)) + "\n"


@router.get(
    "/export",
    summary="All matching feedback with its recommendation, for retraining",
    response_class=StreamingResponse,
    dependencies=[ReadAccess],
    responses={
        200: {
            "description": "CSV (one row per feedback, lists as JSON) or JSON lines.",
            "content": {"text/csv": {}, "application/x-ndjson": {}},
        }
    },
)
def export_feedback(
    database: DatabaseDep,
    format: Annotated[Literal["csv", "jsonl"], Query(description="csv or jsonl")] = "jsonl",
    recommendation_id: ShortText = None,
    decision: Decision | None = None,
    tbm_id: ShortText = None,
    model_id: ShortText = None,
    operator: ShortText = None,
    since: Since = None,
    until: Until = None,
) -> StreamingResponse:
    where = _filter(recommendation_id, decision, tbm_id, model_id, operator, since, until)
    filename = f"feedback.{format}"
    return StreamingResponse(
        _export_lines(database, where, format),
        media_type=EXPORT_MEDIA[format],
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )
