"""index recommendations by (tbm_id, created_at)

Every recommendation reads the machine's latest one; without this index SQLite sorts all of a
machine's rows for it.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_index(
        "ix_recommendations_tbm_id_created_at", "recommendations", ["tbm_id", "created_at"]
    )


def downgrade() -> None:
    op.drop_index("ix_recommendations_tbm_id_created_at", table_name="recommendations")
