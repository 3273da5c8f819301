"""Tables of the recommender service: every recommendation with its request, and the operator's
feedback on it. The trainer's ``retrain`` and ``calibrate`` read these rows (``GET
/feedback/export``'s, or straight from these tables through its own small reader), so column
names are a contract.

A machine's stream is a ledger: ``(tbm_id, stroke)`` is unique (a retried request finds its
stored answer, ``answer``), and a recommendation has one current decision: the feedback that no
later feedback ``corrects`` (a correction names the one it supersedes; both stay).

JSON columns hold plain lists/dicts: ``move`` and ``performed.move`` are lists of
``{"from": i, "to": j}``; ``performed`` is ``{"replace": [...], "move": [...]}`` or null.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    text,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from tbmsim.feedback import DECISIONS

__all__ = ["Base", "Recommendation", "Feedback", "DECISIONS", "utc_now", "new_recommendation_id"]



def utc_now() -> datetime:
    return datetime.now(UTC)


def new_recommendation_id() -> str:
    return str(uuid.uuid4())


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend.

    SQLite has no time zone type and hands back naive datetimes; without this, rows read back
    from SQLite and PostgreSQL would compare and serialise differently.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given for a UTC column; attach a time zone")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    pass


class Recommendation(Base):
    """One answer of ``POST /recommend``, stored with the validated request it answered."""

    __tablename__ = "recommendations"
    __table_args__ = (
        # The machine's latest recommendation is read on every request.
        Index("ix_recommendations_tbm_id_created_at", "tbm_id", "created_at"),
        # The ledger's key; rows without a tbm_id or a stroke are outside it (NULLs are
        # distinct in a unique index on SQLite and PostgreSQL alike).
        Index("uq_recommendations_tbm_id_stroke", "tbm_id", "stroke", unique=True),
    )

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_recommendation_id)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utc_now, index=True)
    tbm_id: Mapped[str | None] = mapped_column(String(128), index=True)
    stroke: Mapped[int | None] = mapped_column(Integer)
    model_id: Mapped[str] = mapped_column(String(200))
    algorithm: Mapped[str] = mapped_column(String(32))
    cutter_life: Mapped[list[float]] = mapped_column(JSON)
    blocky_broken: Mapped[list[int]] = mapped_column(JSON)
    replace: Mapped[list[int]] = mapped_column(JSON)
    move: Mapped[list[dict[str, int]]] = mapped_column(JSON)
    estimated_reward: Mapped[float] = mapped_column(Float)
    do_nothing_reward: Mapped[float] = mapped_column(Float)
    q_value: Mapped[float | None] = mapped_column(Float)
    baseline: Mapped[dict[str, Any]] = mapped_column(JSON)
    warnings: Mapped[list[str]] = mapped_column(JSON)
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    # What the TBM logged for the stroke it just bored (mm per revolution, kN); also in request.
    penetration: Mapped[float | None] = mapped_column(Float)
    thrust: Mapped[float | None] = mapped_column(Float)
    # The answer as sent (JSON), so that a retry gets it back unchanged; null on rows stored
    # before revision 0003.
    answer: Mapped[dict[str, Any] | None] = mapped_column(JSON)

    feedback: Mapped[list[Feedback]] = relationship(
        back_populates="recommendation", order_by="Feedback.id"
    )


class Feedback(Base):
    """What the operator did with a recommendation."""

    __tablename__ = "feedback"
    __table_args__ = (
        CheckConstraint(
            "decision IN ('accepted', 'rejected', 'modified')", name="ck_feedback_decision"
        ),
        # One first decision per recommendation, and each decision corrected at most once: so
        # the decisions on a recommendation are one chain and the current one is its end.
        Index(
            "uq_feedback_first_decision",
            "recommendation_id",
            unique=True,
            sqlite_where=text("corrects IS NULL"),
            postgresql_where=text("corrects IS NULL"),
        ),
        Index("uq_feedback_corrects", "corrects", unique=True),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    recommendation_id: Mapped[str] = mapped_column(
        String(36), ForeignKey("recommendations.id"), index=True
    )
    decision: Mapped[str] = mapped_column(String(16))
    performed: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    operator: Mapped[str | None] = mapped_column(String(200))
    comment: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utc_now, index=True)
    # The earlier decision on the same recommendation that this one supersedes.
    corrects: Mapped[int | None] = mapped_column(
        Integer, ForeignKey("feedback.id", name="fk_feedback_corrects")
    )

    recommendation: Mapped[Recommendation] = relationship(back_populates="feedback")
