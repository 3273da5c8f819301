"""The service keeps its Alembic revision in ``tbm_alembic_version``, apart from Optuna's
``alembic_version``; databases migrated before, with the revision in ``alembic_version`` at
0001 or 0002, are upgraded in place with every row kept; 0003 (the stroke ledger) keeps
retried strokes and repeated decisions. On SQLite and PostgreSQL (a fresh
schema per test)."""

from __future__ import annotations

import subprocess
import sys
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path

import optuna
import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from database_support import BACKENDS, fresh_database_url, legacy_service_database
from sqlalchemy import (
    JSON,
    Float,
    Integer,
    String,
    column,
    create_engine,
    inspect,
    select,
    table,
    text,
)
from sqlalchemy.exc import IntegrityError

from app.db.models import Base, Feedback, Recommendation, UTCDateTime
from app.db.session import (
    LEGACY_VERSION_TABLE,
    VERSION_TABLE,
    Database,
    make_engine,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(params=BACKENDS)
def fresh_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    with fresh_database_url(request.param, tmp_path) as url:
        yield url


# The tables as revisions 0001/0002 made them: the ORM models have the columns of the head.
_LEGACY_RECOMMENDATIONS = table(
    "recommendations",
    column("id", String), column("created_at", UTCDateTime()), column("tbm_id", String),
    column("stroke", Integer), column("model_id", String), column("algorithm", String),
    *(column(name, JSON) for name in (
        "cutter_life", "blocky_broken", "replace", "move", "baseline", "warnings", "request",
    )),
    column("estimated_reward", Float), column("do_nothing_reward", Float),
)
_LEGACY_FEEDBACK = table(
    "feedback",
    column("id", Integer), column("recommendation_id", String), column("decision", String),
    column("operator", String), column("comment", String), column("created_at", UTCDateTime()),
)


def _add_rows(url: str) -> tuple[str, int]:
    engine = make_engine(url)
    try:
        with engine.begin() as conn:
            rec_id = str(uuid.uuid4())
            conn.execute(
                _LEGACY_RECOMMENDATIONS.insert().values(
                    id=rec_id, created_at=datetime.now(UTC), tbm_id="tbm-1", stroke=7,
                    model_id="m", algorithm="TD3", cutter_life=[1.0, 0.25], blocky_broken=[1],
                    replace=[1], move=[], estimated_reward=0.5, do_nothing_reward=0.25,
                    baseline={}, warnings=[], request={"cutter_life": [1.0, 0.25]},
                )
            )
            feedback_id = conn.execute(
                _LEGACY_FEEDBACK.insert()
                .values(
                    recommendation_id=rec_id, decision="accepted", operator="op",
                    comment="kept", created_at=datetime.now(UTC),
                )
                .returning(_LEGACY_FEEDBACK.c.id)
            ).scalar_one()
            return rec_id, feedback_id
    finally:
        engine.dispose()


def _revision(url: str, table: str) -> list[str]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return list(conn.execute(text(f"SELECT version_num FROM {table}")).scalars())
    finally:
        engine.dispose()


def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        return set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def _schema_matches_models(url: str) -> None:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            context = MigrationContext.configure(
                conn, opts={"compare_type": True, "version_table": VERSION_TABLE}
            )
            assert compare_metadata(context, Base.metadata) == []
    finally:
        engine.dispose()


@pytest.mark.parametrize("revision", ["0001", "0003"])
def test_a_database_migrated_before_upgrades_in_place_with_its_rows(fresh_url, revision):
    legacy_service_database(fresh_url, revision)
    assert _revision(fresh_url, LEGACY_VERSION_TABLE) == [revision]
    recommendation_id, feedback_id = _add_rows(fresh_url)

    database = Database(fresh_url)
    try:
        database.migrate()
        database.migrate()
        with database.reading() as session:
            recommendation = session.get(Recommendation, recommendation_id)
            feedback = session.scalars(select(Feedback)).all()
    finally:
        database.dispose()

    assert _revision(fresh_url, VERSION_TABLE) == ["0003"]
    # alembic_version held only the service's revision: it is gone, free for Optuna.
    assert _tables(fresh_url) == {"recommendations", "feedback", VERSION_TABLE}
    _schema_matches_models(fresh_url)  # 0001's database got 0002's index
    assert recommendation.cutter_life == [1.0, 0.25] and recommendation.stroke == 7
    assert [(f.id, f.decision, f.comment) for f in feedback] == [(feedback_id, "accepted", "kept")]


def test_a_database_that_optuna_refused_works_for_both_after_the_upgrade(fresh_url, tmp_path):
    """Issue 18's report: optimize on a database the service had migrated died in Optuna's
    compatibility check (it read the service's 0002 as its own). Its failed start left Optuna's
    tables behind; after the service's upgrade both work on the database."""
    legacy_service_database(fresh_url, "0002")
    recommendation_id, _ = _add_rows(fresh_url)
    with pytest.raises(RuntimeError, match="no longer compatible"):
        optuna.storages.RDBStorage(fresh_url)

    database = Database(fresh_url)
    try:
        database.migrate()
    finally:
        database.dispose()
    storage = optuna.storages.RDBStorage(fresh_url)
    study = optuna.create_study(study_name="after-upgrade", storage=storage)
    study.optimize(lambda trial: trial.suggest_float("x", 0.0, 1.0), n_trials=2)
    storage.engine.dispose()

    database = Database(fresh_url)
    try:
        database.migrate()
        with database.reading() as session:
            assert session.get(Recommendation, recommendation_id) is not None
    finally:
        database.dispose()
    assert _revision(fresh_url, VERSION_TABLE) == ["0003"]
    (optuna_revision,) = _revision(fresh_url, LEGACY_VERSION_TABLE)
    assert optuna_revision.startswith("v")  # Optuna's head, e.g. v3.2.0.a
    assert len(optuna.load_study(study_name="after-upgrade", storage=fresh_url).trials) == 2


def test_another_alembic_users_revision_is_left_alone(fresh_url):
    engine = create_engine(fresh_url)
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE alembic_version (version_num VARCHAR(32) NOT NULL)"))
            conn.execute(text("INSERT INTO alembic_version VALUES ('v3.2.0.a')"))
    finally:
        engine.dispose()
    database = Database(fresh_url)
    try:
        database.migrate()
    finally:
        database.dispose()
    assert _revision(fresh_url, LEGACY_VERSION_TABLE) == ["v3.2.0.a"]
    assert _revision(fresh_url, VERSION_TABLE) == ["0003"]


def test_the_alembic_command_line_upgrades_a_database_migrated_before(tmp_path):
    url = f"sqlite:///{tmp_path / 'legacy.sqlite'}"
    legacy_service_database(url, "0001")
    _add_rows(url)
    result = subprocess.run(
        [sys.executable, "-m", "alembic", "-c", "app/alembic.ini", "upgrade", "head"],
        cwd=REPO, env={"PATH": "/usr/bin:/bin", "TBM_DATABASE_URL": url},
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert result.returncode == 0, result.stderr
    assert _revision(url, VERSION_TABLE) == ["0003"]
    assert LEGACY_VERSION_TABLE not in _tables(url)
    _schema_matches_models(url)


def _legacy_recommendation(conn, stroke: int | None, minute: int) -> str:
    rec_id = str(uuid.uuid4())
    conn.execute(
        _LEGACY_RECOMMENDATIONS.insert().values(
            id=rec_id, created_at=datetime(2026, 12, 20, 8, minute, tzinfo=UTC), tbm_id="tbm-1",
            stroke=stroke, model_id="m", algorithm="TD3", cutter_life=[1.0, 0.25],
            blocky_broken=[], replace=[], move=[], estimated_reward=0.5, do_nothing_reward=0.25,
            baseline={}, warnings=[], request={"cutter_life": [1.0, 0.25], "stroke": stroke},
        )
    )
    return rec_id


def _legacy_decision(conn, rec_id: str, decision: str) -> int:
    return conn.execute(
        _LEGACY_FEEDBACK.insert()
        .values(recommendation_id=rec_id, decision=decision, created_at=datetime.now(UTC))
        .returning(_LEGACY_FEEDBACK.c.id)
    ).scalar_one()


def test_0003_keeps_retried_strokes_and_repeated_decisions(fresh_url):
    """Before 0003 a retry stored a second row for a key and a second decision was stored
    beside the first. The upgrade keeps every row: one row per key stays in the ledger (the one
    with feedback, else the first), the others leave it with their stroke still in ``request``;
    repeated decisions become a chain of corrections, the latest current."""
    legacy_service_database(fresh_url, "0002")
    engine = make_engine(fresh_url)
    try:
        with engine.begin() as conn:
            first = _legacy_recommendation(conn, 7, 1)
            retried = _legacy_recommendation(conn, 7, 2)
            third = _legacy_recommendation(conn, 7, 3)
            other = _legacy_recommendation(conn, 8, 4)
            unkeyed = _legacy_recommendation(conn, None, 5)
            decisions = [_legacy_decision(conn, retried, d) for d in ("accepted", "rejected")]
            once = _legacy_decision(conn, other, "accepted")
    finally:
        engine.dispose()

    database = Database(fresh_url)
    try:
        database.migrate()
        with database.reading() as session:
            rows = {r.id: r for r in session.scalars(select(Recommendation))}
            feedback = {f.id: f for f in session.scalars(select(Feedback))}
        with pytest.raises(IntegrityError), database.writing() as session:
            session.add(Feedback(recommendation_id=other, decision="rejected"))
    finally:
        database.dispose()

    assert set(rows) == {first, retried, third, other, unkeyed}
    # The retried row has the decisions: it keeps the key.
    assert {k: r.stroke for k, r in rows.items()} == {
        first: None, retried: 7, third: None, other: 8, unkeyed: None
    }
    assert rows[first].request["stroke"] == 7 and rows[third].request["stroke"] == 7
    assert {k: (f.decision, f.corrects) for k, f in feedback.items()} == {
        decisions[0]: ("accepted", None),
        decisions[1]: ("rejected", decisions[0]),
        once: ("accepted", None),
    }
    _schema_matches_models(fresh_url)
    assert _revision(fresh_url, VERSION_TABLE) == ["0003"]
