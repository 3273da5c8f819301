"""Reads and writes of recommendations and feedback, shared by the routes, the pages and the
export: the previous state of a machine, the feedback lists and export rows, and the read-only
history views (what a machine sent, what was advised and done, how its cutters' lives went)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Connection, Select, bindparam, func, select
from sqlalchemy.orm import Session, aliased, selectinload

from app.db.models import Feedback, Recommendation
from app.db.session import Database
from app.schemas import (
    FeedbackBrief,
    LifePoint,
    LifeSeries,
    RecommendationRecord,
    TbmSummary,
)
from tbmsim.actions import Plan, apply_plan, plan_from_json

# Re-exported: the export route writes its CSV header from it.
from tbmsim.feedback import EXPORT_COLUMNS as EXPORT_COLUMNS

# Most machines the history lists.
MAX_TBMS = 200


def _latest_for_machine() -> Select[Any]:
    others = aliased(Feedback)
    latest_feedback = (
        select(func.max(others.id))
        .where(others.recommendation_id == Recommendation.id)
        .correlate(Recommendation)
        .scalar_subquery()
    )
    return (
        select(
            Recommendation.cutter_life,
            Recommendation.replace,
            Recommendation.move,
            Feedback.decision,
            Feedback.performed,
            Recommendation.stroke,
        )
        .outerjoin(Feedback, Feedback.id == latest_feedback)
        .where(Recommendation.tbm_id == bindparam("tbm_id"))
        .order_by(Recommendation.created_at.desc())
        .limit(1)
    )


# Built once: constructing the statement costs more than running it, and it runs on every
# recommendation. One round trip, only the columns needed.
_LATEST_FOR_MACHINE = _latest_for_machine()


Reader = Session | Connection | Database
"""Where a hot-path read runs: a session or connection of the caller's, or the database itself
(:meth:`Database.first`, the cheapest way on SQLite)."""


def _first(
    reader: Reader, statement: Select[Any], params: dict[str, Any]
) -> tuple[Any, ...] | None:
    if isinstance(reader, Database):
        return reader.first(statement, params)
    row = reader.execute(statement, params).first()
    return None if row is None else tuple(row)


def previous_life_after(
    reader: Reader, tbm_id: str, n_cutters: int, follows: int | None = None
) -> np.ndarray | None:
    """Life of each cutter after what was done at the machine's last recommendation.

    What was done is the operator's ``performed`` plan when the latest feedback says
    'modified', nothing when it says 'rejected', else the recommended plan. ``follows``: the
    stroke the new state is for; the last recommendation counts only when it is stroke
    ``follows - 1`` (a reader of one stroke's wear must not take a gap for one slow stroke).
    """
    last = _first(reader, _LATEST_FOR_MACHINE, {"tbm_id": tbm_id})
    if last is None:
        return None
    cutter_life, replace, move, decision, performed, stroke = last
    if len(cutter_life) != n_cutters:
        return None
    if follows is not None and stroke != follows - 1:
        return None
    if decision == "rejected":
        plan = Plan()
    elif decision == "modified" and performed:
        plan = plan_from_json(performed, "performed")
    else:
        plan = plan_from_json({"replace": replace, "move": move}, "recommendation")
    return apply_plan(np.asarray(cutter_life, dtype=np.float64), plan).state


def _ledger_position() -> Select[Any]:
    tbm_id, stroke = bindparam("tbm_id"), bindparam("stroke")
    latest = (
        select(func.max(Recommendation.stroke))
        .where(Recommendation.tbm_id == tbm_id)
        .scalar_subquery()
    )
    stored = (
        select(Recommendation.id)
        .where(Recommendation.tbm_id == tbm_id, Recommendation.stroke == stroke)
        .scalar_subquery()
    )
    # Two index seeks on (tbm_id, stroke) in one round trip.
    return select(latest.label("latest_stroke"), stored.label("stored_id"))


_LEDGER_POSITION = _ledger_position()


@dataclass(frozen=True)
class LedgerPosition:
    """Where a request's (tbm_id, stroke) falls in the machine's ledger."""

    latest_stroke: int | None
    """The machine's highest stored stroke (None: no keyed row yet)."""
    stored_id: str | None
    """The recommendation stored under this key, if any."""


@dataclass(frozen=True)
class StoredStroke:
    recommendation_id: str
    stroke: int | None
    request: dict[str, Any]
    answer: dict[str, Any] | None


def ledger_position(reader: Reader, tbm_id: str, stroke: int) -> LedgerPosition:
    row = _first(reader, _LEDGER_POSITION, {"tbm_id": tbm_id, "stroke": stroke})
    assert row is not None  # a SELECT of two scalar subqueries has exactly one row
    latest_stroke, stored_id = row
    return LedgerPosition(latest_stroke, stored_id)


def stored_stroke(
    session: Session | Connection, tbm_id: str, stroke: int
) -> StoredStroke | None:
    """The recommendation stored under (tbm_id, stroke), with its request and answer."""
    row = session.execute(
        select(
            Recommendation.id, Recommendation.stroke, Recommendation.request, Recommendation.answer
        ).where(Recommendation.tbm_id == tbm_id, Recommendation.stroke == stroke)
    ).first()
    if row is None:
        return None
    return StoredStroke(row.id, row.stroke, row.request, row.answer)


def current_decision(session: Session, recommendation_id: str) -> Feedback | None:
    """The decision in force on a recommendation: the end of its chain of corrections, which
    is its newest feedback (a correction is always stored after what it corrects)."""
    return session.scalars(
        select(Feedback)
        .where(Feedback.recommendation_id == recommendation_id)
        .order_by(Feedback.id.desc())
        .limit(1)
    ).first()


@dataclass(frozen=True)
class FeedbackFilter:
    recommendation_id: str | None = None
    decision: str | None = None
    tbm_id: str | None = None
    model_id: str | None = None
    operator: str | None = None
    since: datetime | None = None
    until: datetime | None = None

    def apply(self, stmt: Select[Any]) -> Select[Any]:
        if self.recommendation_id is not None:
            stmt = stmt.where(Feedback.recommendation_id == self.recommendation_id)
        if self.decision is not None:
            stmt = stmt.where(Feedback.decision == self.decision)
        if self.tbm_id is not None:
            stmt = stmt.where(Recommendation.tbm_id == self.tbm_id)
        if self.model_id is not None:
            stmt = stmt.where(Recommendation.model_id == self.model_id)
        if self.operator is not None:
            stmt = stmt.where(Feedback.operator == self.operator)
        if self.since is not None:
            stmt = stmt.where(Feedback.created_at >= self.since)
        if self.until is not None:
            stmt = stmt.where(Feedback.created_at < self.until)
        return stmt


def _joined() -> Select[tuple[Feedback, Recommendation]]:
    return select(Feedback, Recommendation).join(
        Recommendation, Feedback.recommendation_id == Recommendation.id
    )


def list_feedback(
    session: Session, where: FeedbackFilter, limit: int, offset: int
) -> tuple[list[tuple[Feedback, Recommendation]], int]:
    total_stmt = where.apply(
        select(func.count(Feedback.id)).join(
            Recommendation, Feedback.recommendation_id == Recommendation.id
        )
    )
    total = int(session.scalar(total_stmt) or 0)
    stmt = where.apply(_joined()).order_by(Feedback.id).limit(limit).offset(offset)
    rows = [(f, r) for f, r in session.execute(stmt)]
    return rows, total


def iter_feedback(
    session: Session, where: FeedbackFilter, batch: int = 500
) -> Iterator[tuple[Feedback, Recommendation]]:
    stmt = where.apply(_joined()).order_by(Feedback.id).execution_options(yield_per=batch)
    # Rows unpack like (feedback, recommendation) tuples.
    yield from session.execute(stmt)  # type: ignore[misc]


def export_row(feedback: Feedback, rec: Recommendation) -> dict[str, Any]:
    """One training example: the state, what the model said and what the operator did; its
    keys are :data:`tbmsim.feedback.EXPORT_COLUMNS`, in order (``trainer retrain`` reads them)."""
    performed = feedback.performed
    return {
        "feedback_id": feedback.id,
        "feedback_created_at": feedback.created_at.isoformat(),
        "decision": feedback.decision,
        "operator": feedback.operator,
        "comment": feedback.comment,
        "recommendation_id": rec.id,
        "recommendation_created_at": rec.created_at.isoformat(),
        "tbm_id": rec.tbm_id,
        "stroke": rec.stroke,
        "model_id": rec.model_id,
        "algorithm": rec.algorithm,
        "cutter_life": rec.cutter_life,
        "blocky_broken": rec.blocky_broken,
        "replace": rec.replace,
        "move": rec.move,
        "performed_replace": performed["replace"] if performed else None,
        "performed_move": performed["move"] if performed else None,
        "estimated_reward": rec.estimated_reward,
        "do_nothing_reward": rec.do_nothing_reward,
        "q_value": rec.q_value,
        "baseline_replace": rec.baseline.get("replace"),
        "baseline_move": rec.baseline.get("move"),
        "baseline_reward": rec.baseline.get("estimated_reward"),
        "corrects": feedback.corrects,
    }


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
        planner=(row.answer or {}).get("planner"),
        feedback=[
            FeedbackBrief(
                id=f.id,
                decision=f.decision,
                performed=f.performed,
                operator=f.operator,
                comment=f.comment,
                created_at=f.created_at,
                corrects=f.corrects,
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
