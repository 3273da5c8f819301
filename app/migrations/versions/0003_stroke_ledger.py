"""a machine's stream is a ledger: unique (tbm_id, stroke), one current decision

- ``recommendations`` gains ``penetration`` and ``thrust`` (what the TBM logged for the stroke)
  and ``answer`` (the answer as sent, for retries), and a unique index on ``(tbm_id, stroke)``.
- ``feedback`` gains ``corrects`` (the decision a correction supersedes), a unique index on it
  and a partial one on ``recommendation_id`` where ``corrects`` is null: one first decision.

Existing rows are kept. Before this revision a retry stored a second row for a key; of each
such group the row with feedback (else the first stored) keeps the key, the others keep every
column but have ``stroke`` set to null (their ``request`` still holds the stroke sent), so they
stay in the history outside the ledger. Several decisions stored on one recommendation become
a chain in the order they were stored, each later one correcting the one before, which is how
the service already read them (the latest decision wins).

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-21
"""

import logging
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

log = logging.getLogger("alembic.runtime.migration")

_recommendations = sa.table(
    "recommendations",
    sa.column("id", sa.String),
    sa.column("tbm_id", sa.String),
    sa.column("stroke", sa.Integer),
    sa.column("created_at", sa.DateTime),
)
_feedback = sa.table(
    "feedback",
    sa.column("id", sa.Integer),
    sa.column("recommendation_id", sa.String),
    sa.column("corrects", sa.Integer),
)


def _take_duplicate_keys_out_of_the_ledger(conn: sa.Connection) -> int:
    r, f = _recommendations.c, _feedback.c
    groups = conn.execute(
        sa.select(r.tbm_id, r.stroke)
        .where(r.tbm_id.is_not(None), r.stroke.is_not(None))
        .group_by(r.tbm_id, r.stroke)
        .having(sa.func.count() > 1)
    ).all()
    moved = 0
    has_feedback = (
        sa.select(sa.func.count(f.id)).where(f.recommendation_id == r.id).scalar_subquery()
    )
    for tbm_id, stroke in groups:
        ids = conn.execute(
            sa.select(r.id)
            .where(r.tbm_id == tbm_id, r.stroke == stroke)
            .order_by((has_feedback > 0).desc(), r.created_at, r.id)
        ).scalars().all()
        for rec_id in ids[1:]:
            conn.execute(sa.update(_recommendations).where(r.id == rec_id).values(stroke=None))
            moved += 1
    return moved


def _chain_decisions(conn: sa.Connection) -> int:
    f = _feedback.c
    recs = conn.execute(
        sa.select(f.recommendation_id).group_by(f.recommendation_id).having(sa.func.count() > 1)
    ).scalars().all()
    chained = 0
    for rec_id in recs:
        ids = conn.execute(
            sa.select(f.id).where(f.recommendation_id == rec_id).order_by(f.id)
        ).scalars().all()
        for before, after in zip(ids, ids[1:], strict=False):
            conn.execute(sa.update(_feedback).where(f.id == after).values(corrects=before))
            chained += 1
    return chained


def upgrade() -> None:
    op.add_column("recommendations", sa.Column("penetration", sa.Float(), nullable=True))
    op.add_column("recommendations", sa.Column("thrust", sa.Float(), nullable=True))
    op.add_column("recommendations", sa.Column("answer", sa.JSON(), nullable=True))
    with op.batch_alter_table("feedback") as batch:
        batch.add_column(sa.Column("corrects", sa.Integer(), nullable=True))
        batch.create_foreign_key("fk_feedback_corrects", "feedback", ["corrects"], ["id"])
    conn = op.get_bind()
    moved = _take_duplicate_keys_out_of_the_ledger(conn)
    chained = _chain_decisions(conn)
    if moved or chained:
        log.info(
            "0003: %d retried recommendation(s) taken out of the (tbm_id, stroke) ledger, "
            "%d later decision(s) chained as corrections", moved, chained,
        )
    op.create_index(
        "uq_recommendations_tbm_id_stroke", "recommendations", ["tbm_id", "stroke"], unique=True
    )
    op.create_index(
        "uq_feedback_first_decision",
        "feedback",
        ["recommendation_id"],
        unique=True,
        sqlite_where=sa.text("corrects IS NULL"),
        postgresql_where=sa.text("corrects IS NULL"),
    )
    op.create_index("uq_feedback_corrects", "feedback", ["corrects"], unique=True)


def downgrade() -> None:
    # The strokes taken out of the ledger and the chain of corrections are not put back: the
    # rows themselves are all still there.
    op.drop_index("uq_feedback_corrects", table_name="feedback")
    op.drop_index("uq_feedback_first_decision", table_name="feedback")
    with op.batch_alter_table("feedback") as batch:
        batch.drop_constraint("fk_feedback_corrects", type_="foreignkey")
        batch.drop_column("corrects")
    op.drop_index("uq_recommendations_tbm_id_stroke", table_name="recommendations")
    op.drop_column("recommendations", "answer")
    op.drop_column("recommendations", "thrust")
    op.drop_column("recommendations", "penetration")
