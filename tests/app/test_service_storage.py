"""Storage on SQLite and PostgreSQL: migrations, durability across restarts, concurrent writes.

The PostgreSQL cases run when TBM_TEST_POSTGRES_URL is set (``.ci/run`` sets it) and fail
under CI=true when it is not.
"""

from __future__ import annotations

import json
import sqlite3
from concurrent.futures import ThreadPoolExecutor

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from app_support import SMALL_N
from sqlalchemy import inspect, select, text
from sqlalchemy.exc import IntegrityError

from app.db.models import Base, Feedback, Recommendation
from app.db.session import VERSION_TABLE, Database


def _recommendation(**fields) -> Recommendation:
    values = {
        "model_id": "m",
        "algorithm": "TD3",
        "cutter_life": [1.0, 0.5],
        "blocky_broken": [],
        "replace": [],
        "move": [],
        "estimated_reward": 1.0,
        "do_nothing_reward": 1.0,
        "baseline": {},
        "warnings": [],
        "request": {},
        **fields,
    }
    return Recommendation(**values)


def test_migration_creates_exactly_the_models_tables(storage_url):
    database = Database(storage_url)
    try:
        database.migrate()
        database.migrate()  # a second start-up is a no-op
        tables = set(inspect(database.engine).get_table_names())
        assert tables == {"recommendations", "feedback", VERSION_TABLE}
        with database.engine.connect() as conn:
            context = MigrationContext.configure(
                conn, opts={"compare_type": True, "version_table": VERSION_TABLE}
            )
            assert compare_metadata(context, Base.metadata) == []
            revision = conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar()
            assert revision == "0003"
    finally:
        database.dispose()


def test_rows_round_trip_with_json_and_aware_times(storage_url):
    database = Database(storage_url)
    try:
        database.migrate()
        with database.writing() as session:
            rec = _recommendation(
                tbm_id="T", move=[{"from": 3, "to": 1}], q_value=None, baseline={"a": [1, 2]}
            )
            session.add(rec)
        with database.reading() as session:
            stored = session.get(Recommendation, rec.id)
            assert stored.move == [{"from": 3, "to": 1}]
            assert stored.baseline == {"a": [1, 2]} and stored.q_value is None
            assert stored.created_at.utcoffset().total_seconds() == 0
            assert len(stored.id) == 36
    finally:
        database.dispose()


def test_json_columns_keep_their_values_and_encoded_text_is_stored_as_it_is(storage_url):
    from app.db.session import JsonText, encode_json

    odd = {"w": ["\u2192 \"x\"", "tab\there"], "f": [1e-05, 0.1 + 0.2, 1e300, -0.0], "n": None}
    assert json.loads(encode_json(odd)) == odd
    assert encode_json(JsonText('{"a": [1,  2]}')) == '{"a": [1,  2]}'
    database = Database(storage_url)
    try:
        database.migrate()
        with database.writing() as session:
            session.add(_recommendation(id="odd", baseline=odd, answer=JsonText('{"k":[1,2.5]}')))
        with database.reading() as session:
            stored = session.get(Recommendation, "odd")
            assert stored.baseline == odd
            assert stored.answer == {"k": [1, 2.5]}
    finally:
        database.dispose()


def test_the_hot_path_read_equals_a_connections(storage_url):
    from app.db import crud

    database = Database(storage_url)
    try:
        database.migrate()
        with database.writing() as session:
            for stroke in (3, 5):
                session.add(_recommendation(tbm_id="L", stroke=stroke, cutter_life=[0.5, 0.0],
                                            replace=[1]))
        for tbm_id, stroke in (("L", 5), ("L", 4), ("L", 9), ("nobody", 1)):
            with database.single_read() as conn:
                expected = crud.ledger_position(conn, tbm_id, stroke)
            assert crud.ledger_position(database, tbm_id, stroke) == expected
        assert crud.ledger_position(database, "L", 5).latest_stroke == 5
        assert crud.ledger_position(database, "L", 9).stored_id is None
        assert crud.previous_life_after(database, "L", 2).tolist() == [0.5, 1.0]
        assert crud.previous_life_after(database, "nobody", 2) is None
        # After dispose() (a restart of the app in the same process) it reads again.
        database.dispose()
        assert crud.ledger_position(database, "L", 5).latest_stroke == 5
    finally:
        database.dispose()


def test_a_failed_write_changes_nothing(storage_url):
    database = Database(storage_url)
    try:
        database.migrate()
        with database.writing() as session:
            session.add(_recommendation(id="kept"))
        with pytest.raises(IntegrityError), database.writing() as session:
            session.add(_recommendation(id="rolled-back"))
            session.add(Feedback(recommendation_id="no-such", decision="accepted"))
        with pytest.raises(IntegrityError), database.writing() as session:
            session.add(Feedback(recommendation_id="kept", decision="perhaps"))
        with database.reading() as session:
            assert session.scalars(select(Recommendation.id)).all() == ["kept"]
            assert session.scalars(select(Feedback)).all() == []
    finally:
        database.dispose()


def test_feedback_survives_a_restart(make_client, storage_url):
    first = make_client(database_url=storage_url)
    rec = first.post(
        "/recommend", json={"cutter_life": [0.5] * SMALL_N, "model": "small-idle", "tbm_id": "R"}
    ).json()["recommendation_id"]
    created = first.post(
        "/feedback", json={"recommendation_id": rec, "decision": "rejected", "comment": "later"}
    ).json()
    first.__exit__(None, None, None)  # shut down: the engine is disposed

    second = make_client(database_url=storage_url)
    page = second.get("/feedback").json()
    assert page["total"] == 1
    assert page["items"][0] == created
    exported = second.get("/feedback/export").text
    assert rec in exported


def test_sqlite_is_durable_on_commit(tmp_path):
    url = f"sqlite:///{tmp_path}/durable.sqlite"
    database = Database(url)
    try:
        database.migrate()
        with database.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 10_000
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        with database.writing() as session:
            session.add(_recommendation(id="committed"))
        # Another connection, as another process would open it, sees the committed row at once.
        raw = sqlite3.connect(tmp_path / "durable.sqlite")
        try:
            assert raw.execute("SELECT id FROM recommendations").fetchall() == [("committed",)]
        finally:
            raw.close()
    finally:
        database.dispose()


def test_sqlite_synchronous_setting_reaches_every_connection(make_client, tmp_path, monkeypatch):
    from pydantic import ValidationError

    from app.core.config import Settings

    assert Settings().sqlite_synchronous == "FULL"  # durable on commit unless asked otherwise
    monkeypatch.setenv("TBM_SQLITE_SYNCHRONOUS", "normal")
    assert Settings().sqlite_synchronous == "NORMAL"
    monkeypatch.setenv("TBM_SQLITE_SYNCHRONOUS", "OFF")
    with pytest.raises(ValidationError, match="sqlite_synchronous"):
        Settings()
    monkeypatch.delenv("TBM_SQLITE_SYNCHRONOUS")
    client = make_client(
        database_url=f"sqlite:///{tmp_path}/normal.sqlite", sqlite_synchronous="NORMAL"
    )
    database = client.app.state.database
    with database.single_read() as conn:
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
    with database.write_connection() as conn:
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1
    with pytest.raises(ValueError, match="sqlite_synchronous"):
        Database(f"sqlite:///{tmp_path}/bad.sqlite", "OFF")


def test_sqlite_folder_is_created(tmp_path):
    database = Database(f"sqlite:///{tmp_path}/deep/er/service.sqlite")
    try:
        database.migrate()
        assert (tmp_path / "deep" / "er" / "service.sqlite").is_file()
    finally:
        database.dispose()


def test_concurrent_feedback_writes_lose_nothing(make_client, storage_url):
    client = make_client(database_url=storage_url)
    threads, per_thread = 8, 25
    # One decision per recommendation (issue 15): each write answers a recommendation of its own.
    recs = [
        client.post(
            "/recommend", json={"cutter_life": [0.5] * SMALL_N, "model": "small-replace"}
        ).json()["recommendation_id"]
        for _ in range(threads * per_thread)
    ]

    def write(worker: int) -> list[int]:
        statuses = []
        for i in range(per_thread):
            response = client.post(
                "/feedback",
                json={
                    "recommendation_id": recs[worker * per_thread + i],
                    "decision": "accepted",
                    "operator": f"w{worker}",
                    "comment": str(i),
                },
            )
            statuses.append(response.status_code)
        return statuses

    def recommend(worker: int) -> list[int]:
        return [
            client.post(
                "/recommend",
                json={"cutter_life": [0.5] * SMALL_N, "model": "small-idle", "tbm_id": "C"},
            ).status_code
            for _ in range(10)
        ]

    with ThreadPoolExecutor(max_workers=threads + 2) as pool:
        writes = list(pool.map(write, range(threads)))
        reads = list(pool.map(recommend, range(2)))
    assert all(code == 201 for codes in writes for code in codes)
    assert all(code == 200 for codes in reads for code in codes)
    page = client.get("/feedback", params={"limit": 500}).json()
    assert page["total"] == threads * per_thread
    seen = {(item["operator"], item["comment"]) for item in page["items"]}
    assert seen == {(f"w{w}", str(i)) for w in range(threads) for i in range(per_thread)}
    assert len({item["id"] for item in page["items"]}) == threads * per_thread


def _row(rec_id: str, **fields) -> dict:
    from app.db.models import utc_now

    values = {
        "id": rec_id,
        "created_at": utc_now(),
        "tbm_id": None,
        "stroke": None,
        "model_id": "m",
        "algorithm": "TD3",
        "cutter_life": [1.0],
        "blocky_broken": [],
        "replace": [],
        "move": [],
        "estimated_reward": 1.0,
        "do_nothing_reward": 1.0,
        "q_value": None,
        "baseline": {},
        "warnings": [],
        "request": {},
        "penetration": None,
        "thrust": None,
        "answer": None,
    }
    return {**values, **fields}


def test_the_sqlite_writer_stores_exactly_what_a_core_insert_stores(tmp_path):
    from datetime import UTC, datetime

    from app.db.writer import _INSERT, RecommendationWriter

    path = tmp_path / "writer.sqlite"
    database = Database(f"sqlite:///{path}")
    database.migrate()
    writer = RecommendationWriter(database)
    content = {
        "created_at": datetime(2026, 12, 12, 8, 30, 15, 123456, tzinfo=UTC),
        "tbm_id": "TBM-\u00e9", "stroke": 7, "cutter_life": [0.25, 1.0, 0.0, 1e-12],
        "blocky_broken": [2], "replace": [2], "move": [{"from": 3, "to": 1}],
        "estimated_reward": 0.1 + 0.2, "q_value": -1.5,
        "baseline": {"policy": "urgency(horizon=50)", "replace": [2], "warnings": ["\u2192 x"]},
        "warnings": ["a \"quoted\" warning"], "request": {"cutter_life": [0.25], "model": None},
    }
    try:
        writer.store(_row("driver", **content))
        with database.write_connection() as conn:
            # Another stroke: (tbm_id, stroke) is the ledger's unique key.
            conn.execute(_INSERT, [_row("core", **{**content, "stroke": 8})])
    finally:
        writer.close()
        database.dispose()
    with sqlite3.connect(path) as raw:
        raw.row_factory = sqlite3.Row
        stored = {r["id"]: dict(r) for r in raw.execute("SELECT * FROM recommendations")}
    assert stored["driver"]["stroke"] == 7 and stored["core"]["stroke"] == 8
    assert {k: v for k, v in stored["driver"].items() if k not in ("id", "stroke")} == {
        k: v for k, v in stored["core"].items() if k not in ("id", "stroke")
    }
    # Read back through the ORM, the row is what was sent.
    reread = Database(f"sqlite:///{path}")
    try:
        with reread.reading() as session:
            row = session.get(Recommendation, "driver")
            assert row.created_at == content["created_at"]
            assert row.move == [{"from": 3, "to": 1}] and row.q_value == -1.5
    finally:
        reread.dispose()


def test_group_commit_stores_every_row_and_fails_only_the_bad_one(storage_url):
    from app.db.writer import RecommendationWriter, WriterStoppedError

    database = Database(storage_url)
    database.migrate()
    writer = RecommendationWriter(database)
    try:
        rows = [_row(f"r{i}") for i in range(60)]
        rows[17]["model_id"] = None  # NOT NULL: this row cannot be stored
        with ThreadPoolExecutor(max_workers=12) as pool:
            futures = [pool.submit(writer.store, row) for row in rows]
        failed = [i for i, f in enumerate(futures) if f.exception() is not None]
        assert failed == [17]
        writer.close()
        with pytest.raises(WriterStoppedError):
            writer.store(_row("late"))
        with database.reading() as session:
            stored = set(session.scalars(select(Recommendation.id)))
        assert stored == {f"r{i}" for i in range(60)} - {"r17"}
    finally:
        writer.close()
        database.dispose()


def test_a_recommendation_that_cannot_be_stored_is_503(client, monkeypatch):
    def broken(rows):
        raise OSError("disk full")

    monkeypatch.setattr(client.app.state.writer, "_insert", broken)
    response = client.post(
        "/recommend", json={"cutter_life": [1.0] * SMALL_N, "model": "small-idle"}
    )
    assert response.status_code == 503
    assert "could not be stored" in response.json()["detail"]
