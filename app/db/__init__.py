"""Storage of recommendations and operator feedback (SQLAlchemy 2.0, Alembic migrations)."""
