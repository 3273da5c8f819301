"""A TBM's stream is a ledger keyed by (tbm_id, stroke) (issue 15): retries get the stored
answer, a different body or a stale stroke a 409, one decision per recommendation with explicit
corrections, and the stroke's penetration and thrust checked and stored. On SQLite and, with
TBM_TEST_POSTGRES_URL, PostgreSQL."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import pytest
from app_support import API_KEY, SMALL_N
from sqlalchemy import func, select

from app.db.models import Feedback, Recommendation


def _body(stroke: int | None, tbm_id: str | None = "L-1", life: float = 0.5, **extra) -> dict:
    body = {"cutter_life": [life] * SMALL_N, "model": "small-replace", **extra}
    if tbm_id is not None:
        body["tbm_id"] = tbm_id
    if stroke is not None:
        body["stroke"] = stroke
    return body


def _rows(client, tbm_id: str | None = None) -> list[Recommendation]:
    with client.app.state.database.reading() as session:
        stmt = select(Recommendation).order_by(Recommendation.created_at)
        if tbm_id is not None:
            stmt = stmt.where(Recommendation.tbm_id == tbm_id)
        return list(session.scalars(stmt))


@pytest.fixture
def ledger(make_client, storage_url):
    return make_client(database_url=storage_url)


def test_a_retry_with_the_same_body_gets_the_stored_answer(ledger):
    first = ledger.post("/recommend", json=_body(3))
    assert first.status_code == 200, first.text
    assert "Idempotent-Replayed" not in first.headers
    again = ledger.post("/recommend", json=_body(3))
    assert again.status_code == 200, again.text
    assert again.headers["Idempotent-Replayed"] == "true"
    # The same answer, byte for byte as JSON: id, time, plans, scores.
    assert again.json() == first.json()
    assert [r.id for r in _rows(ledger, "L-1")] == [first.json()["recommendation_id"]]
    # The header is part of the contract: the 200 of POST /recommend declares it.
    ok = ledger.get("/openapi.json").json()["paths"]["/recommend"]["post"]["responses"]["200"]
    assert ok["headers"]["Idempotent-Replayed"]["schema"] == {"type": "string", "enum": ["true"]}


def test_a_different_body_for_a_stored_key_is_409_naming_the_stored_one(ledger):
    stored = ledger.post("/recommend", json=_body(3)).json()["recommendation_id"]
    for changed in (_body(3, life=0.4), _body(3, blocky_broken=[1]), _body(3, penetration=5.0)):
        reply = ledger.post("/recommend", json=changed)
        assert reply.status_code == 409, reply.text
        body = reply.json()
        assert body["recommendation_id"] == stored and stored in body["detail"]
        assert body["tbm_id"] == "L-1" and body["stroke"] == 3 and body["latest_stroke"] == 3
        assert "different body" in body["detail"]
    assert len(_rows(ledger, "L-1")) == 1


def test_a_stroke_below_the_latest_is_409_and_a_new_tbm_id_starts_a_new_drive(ledger):
    ids = {s: ledger.post("/recommend", json=_body(s)).json()["recommendation_id"] for s in (5, 9)}
    stale = ledger.post("/recommend", json=_body(7))
    assert stale.status_code == 409, stale.text
    body = stale.json()
    assert body["latest_stroke"] == 9 and body["recommendation_id"] == ids[9]
    assert "below the machine's latest stroke 9" in body["detail"]
    assert "new tbm_id" in body["detail"]
    # An exact retry of an older stored stroke still gets its answer.
    retry = ledger.post("/recommend", json=_body(5))
    assert retry.status_code == 200 and retry.json()["recommendation_id"] == ids[5]
    # A counter reset: the same machine under a new id (docs/service.md, "The stroke ledger").
    reset = ledger.post("/recommend", json=_body(0, tbm_id="L-1/drive-2"))
    assert reset.status_code == 200, reset.text
    assert [r.stroke for r in _rows(ledger, "L-1")] == [5, 9]
    assert [r.stroke for r in _rows(ledger, "L-1/drive-2")] == [0]


def test_requests_without_a_key_are_outside_the_ledger(ledger):
    for body in (_body(None), _body(None), _body(4, tbm_id=None), _body(4, tbm_id=None)):
        assert ledger.post("/recommend", json=body).status_code == 200
    # Without a stroke the machine's ledger has no latest: a keyed stroke 0 is new.
    assert ledger.post("/recommend", json=_body(0)).status_code == 200
    assert len(_rows(ledger)) == 5


def test_penetration_and_thrust_are_stored(ledger):
    reply = ledger.post("/recommend", json=_body(1, penetration=6.25, thrust=12_000))
    assert reply.status_code == 200, reply.text
    (row,) = _rows(ledger, "L-1")
    assert row.penetration == 6.25 and row.thrust == 12_000.0
    assert row.request["penetration"] == 6.25
    assert row.answer == reply.json()


@pytest.mark.parametrize(
    ("raw", "field", "rule"),
    [
        ('"penetration": NaN', "penetration", "finite"),
        ('"penetration": Infinity', "penetration", "finite"),
        ('"penetration": -1.5', "penetration", "greater than 0"),
        ('"penetration": 0', "penetration", "greater than 0"),
        ('"penetration": 5000', "penetration", "less than or equal to 1000"),
        # JSON numbers only (issue 20): no text, no numeric string, no boolean.
        ('"penetration": "fast"', "penetration", "Input should be a number, not str"),
        ('"penetration": "5"', "penetration", "Input should be a number, not str"),
        ('"penetration": true', "penetration", "Input should be a number, not a boolean"),
        ('"thrust": "12000"', "thrust", "Input should be a number, not str"),
        ('"thrust": false', "thrust", "Input should be a number, not a boolean"),
        ('"thrust": NaN', "thrust", "finite"),
        ('"thrust": -Infinity', "thrust", "finite"),
        ('"thrust": -10', "thrust", "greater than or equal to 0"),
    ],
)
def test_bad_penetration_or_thrust_is_422_naming_the_field(ledger, raw, field, rule):
    life = json.dumps([0.5] * SMALL_N)
    content = f'{{"cutter_life": {life}, "model": "small-replace", "tbm_id": "L-1", "stroke": 1, '
    reply = ledger.post(
        "/recommend", content=content + raw + "}", headers={"content-type": "application/json"}
    )
    assert reply.status_code == 422, reply.text
    message = reply.json()["message"]
    assert message.startswith(f"{field}: ") and rule in message
    assert _rows(ledger) == []


def test_concurrent_retries_of_one_key_store_it_once(ledger):
    """16 threads send the same stroke at once (the in-process writer batches them); another
    16 race two different bodies for one key: one body wins, the other gets 409 naming it."""
    with ThreadPoolExecutor(max_workers=16) as pool:
        same = list(pool.map(lambda _: ledger.post("/recommend", json=_body(1)), range(16)))
        raced = list(
            pool.map(
                lambda i: ledger.post("/recommend", json=_body(2, life=0.5 if i % 2 else 0.4)),
                range(16),
            )
        )
    assert {r.status_code for r in same} == {200}
    assert len({r.json()["recommendation_id"] for r in same}) == 1
    winners = {r.json()["recommendation_id"] for r in raced if r.status_code == 200}
    losers = {r.json()["recommendation_id"] for r in raced if r.status_code == 409}
    assert len(winners) == 1 and losers == winners
    assert sorted(r.status_code for r in raced) == [200] * 8 + [409] * 8
    with ledger.app.state.database.reading() as session:
        counts = session.execute(
            select(Recommendation.stroke, func.count())
            .where(Recommendation.tbm_id == "L-1")
            .group_by(Recommendation.stroke)
        ).all()
    assert sorted(counts) == [(1, 1), (2, 1)]


def _decide(client, rec: str, decision: str = "accepted", **extra):
    return client.post("/feedback", json={"recommendation_id": rec, "decision": decision, **extra})


def test_a_second_decision_is_409_with_the_first(ledger):
    rec = ledger.post("/recommend", json=_body(1)).json()["recommendation_id"]
    first = _decide(ledger, rec, operator="kari")
    assert first.status_code == 201, first.text
    second = _decide(ledger, rec, "rejected")
    assert second.status_code == 409, second.text
    body = second.json()
    assert body["current"] == first.json()
    assert f"feedback {first.json()['id']}, accepted" in body["detail"]
    assert f'"corrects": {first.json()["id"]}' in body["detail"]
    assert ledger.get("/feedback").json()["total"] == 1


def test_a_correction_supersedes_the_decision_and_keeps_both(ledger):
    rec = ledger.post("/recommend", json=_body(1)).json()["recommendation_id"]
    first = _decide(ledger, rec).json()
    performed = {"replace": [0], "move": []}
    fix = _decide(ledger, rec, "modified", performed=performed, corrects=first["id"])
    assert fix.status_code == 201, fix.text
    assert fix.json()["corrects"] == first["id"] and fix.json()["performed"] == performed
    history = ledger.get("/feedback", params={"recommendation_id": rec}).json()["items"]
    assert [(f["decision"], f["corrects"]) for f in history] == [
        ("accepted", None), ("modified", first["id"])
    ]
    # What the next stroke starts from follows the correction.
    from app.db import crud

    with ledger.app.state.database.reading() as session:
        assert crud.previous_life_after(session, "L-1", SMALL_N).tolist()[0] == 1.0
        assert crud.current_decision(session, rec).id == fix.json()["id"]
    # Correcting the superseded decision again is a 409 naming the current one.
    late = _decide(ledger, rec, "rejected", corrects=first["id"])
    assert late.status_code == 409 and late.json()["current"]["id"] == fix.json()["id"]
    assert "has a newer decision than feedback" in late.json()["detail"]


def test_a_correction_must_name_a_decision_on_the_same_recommendation(ledger):
    a = ledger.post("/recommend", json=_body(1)).json()["recommendation_id"]
    b = ledger.post("/recommend", json=_body(2)).json()["recommendation_id"]
    on_a = _decide(ledger, a).json()
    for corrects in (on_a["id"], 999_999):
        reply = _decide(ledger, b, corrects=corrects)
        assert reply.status_code == 422, reply.text
        assert reply.json()["message"].startswith("corrects: ")
    # A correction of nothing: b has no decision yet, so there is nothing to correct.
    assert _decide(ledger, b, corrects=0).status_code == 422
    assert ledger.get("/feedback").json()["total"] == 1


def test_concurrent_first_decisions_store_one(ledger):
    rec = ledger.post("/recommend", json=_body(1)).json()["recommendation_id"]
    with ThreadPoolExecutor(max_workers=8) as pool:
        replies = list(pool.map(lambda i: _decide(ledger, rec, comment=str(i)), range(8)))
    assert sorted(r.status_code for r in replies) == [201] + [409] * 7
    (won,) = [r.json() for r in replies if r.status_code == 201]
    assert all(r.json()["current"] == won for r in replies if r.status_code == 409)
    with ledger.app.state.database.reading() as session:
        assert session.scalar(select(func.count(Feedback.id))) == 1


def test_with_a_key_the_ledger_and_the_decisions_need_it(make_client, storage_url):
    """A service run with TBM_API_KEY (issue 20) checks the key before the ledger: without it a
    retry, another body and a stale stroke are all 401 and reveal nothing stored; with it the
    ledger and the one-decision rule answer as on an open service."""
    keyed = make_client(database_url=storage_url, api_key=API_KEY)
    ok = {"X-API-Key": API_KEY}
    first = keyed.post("/recommend", json=_body(3), headers=ok)
    assert first.status_code == 200, first.text
    rec = first.json()["recommendation_id"]
    for body in (_body(3), _body(3, life=0.4), _body(2)):
        reply = keyed.post("/recommend", json=body)
        assert reply.status_code == 401 and rec not in reply.text
    again = keyed.post("/recommend", json=_body(3), headers=ok)
    assert again.headers["Idempotent-Replayed"] == "true" and again.json() == first.json()
    assert keyed.post("/recommend", json=_body(3, life=0.4), headers=ok).status_code == 409
    assert keyed.post("/recommend", json=_body(2), headers=ok).status_code == 409
    decision = keyed.post("/feedback", json={"recommendation_id": rec, "decision": "accepted"},
                          headers=ok)
    assert decision.status_code == 201, decision.text
    correction = {"recommendation_id": rec, "decision": "rejected",
                  "corrects": decision.json()["id"]}
    assert keyed.post("/feedback", json=correction).status_code == 401
    assert keyed.post("/feedback", json={**correction, "corrects": None},
                      headers=ok).status_code == 409
    corrected = keyed.post("/feedback", json=correction, headers=ok)
    assert corrected.status_code == 201 and corrected.json()["corrects"] == decision.json()["id"]
    assert [r.id for r in _rows(keyed)] == [rec]
