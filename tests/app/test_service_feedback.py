"""POST/GET /feedback and the export for retraining."""

from __future__ import annotations

import csv
import io
import json

import pytest
from app_support import API_KEY, SMALL_N, full_life


def _recommend(client, tbm_id: str = "TBM-1", model: str = "small-idle", **extra) -> str:
    body = {"cutter_life": [0.5] * SMALL_N, "model": model, "tbm_id": tbm_id, **extra}
    response = client.post("/recommend", json=body)
    assert response.status_code == 200, response.text
    return response.json()["recommendation_id"]


def test_feedback_is_stored_and_listed(client):
    rec = _recommend(client)
    response = client.post(
        "/feedback",
        json={
            "recommendation_id": rec,
            "decision": "accepted",
            "operator": "kari",
            "comment": "ok",
        },
    )
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["recommendation_id"] == rec
    assert created["decision"] == "accepted" and created["performed"] is None
    assert created["tbm_id"] == "TBM-1" and created["model_id"] == "small-idle"
    page = client.get("/feedback").json()
    assert page["total"] == 1 and page["items"] == [created]


def test_modified_feedback_keeps_the_performed_plan(client):
    rec = _recommend(client)
    performed = {"replace": [0], "move": [{"from": 4, "to": 1}]}
    response = client.post(
        "/feedback", json={"recommendation_id": rec, "decision": "modified", "performed": performed}
    )
    assert response.status_code == 201, response.text
    assert response.json()["performed"] == performed
    assert client.get("/feedback").json()["items"][0]["performed"] == performed


def test_unknown_recommendation_is_404(client):
    response = client.post(
        "/feedback",
        json={"recommendation_id": "00000000-0000-4000-8000-000000000000", "decision": "rejected"},
    )
    assert response.status_code == 404
    assert "does not exist" in response.json()["detail"]


@pytest.mark.parametrize(
    ("extra", "field", "rule"),
    [
        ({"decision": "modified"}, "body.performed", "required when decision is 'modified'"),
        (
            {"decision": "accepted", "performed": {"replace": [1]}},
            "body.performed",
            "only allowed when decision is 'modified'",
        ),
        ({"decision": "maybe"}, "body.decision", "'accepted', 'rejected' or 'modified'"),
        (
            {"decision": "modified", "performed": {"move": [{"from": 1, "to": 3}]}},
            "body.performed.move",
            "outward move",
        ),
        (
            {"decision": "modified", "performed": {"replace": [5]}},
            "body.performed.replace",
            "outside 0..4",
        ),
        ({"decision": "rejected", "comment": "x" * 2001}, "body.comment", "at most 2000"),
    ],
)
def test_bad_feedback_is_422_naming_the_field(client, extra, field, rule):
    rec = _recommend(client)
    response = client.post("/feedback", json={"recommendation_id": rec, **extra})
    assert response.status_code == 422, response.text
    fields = [".".join(str(p) for p in e["loc"]) for e in response.json()["detail"]]
    assert field in fields
    assert rule in response.json()["message"]
    assert client.get("/feedback").json()["total"] == 0


def test_filters_and_paging(client):
    # One decision per recommendation (issue 15): each of the 7 on its own recommendation.
    recs = [_recommend(client, tbm_id="A" if i % 2 else "B") for i in range(7)]
    other_model = _recommend(client, tbm_id="A", model="small-replace")
    for i in range(7):
        client.post(
            "/feedback",
            json={
                "recommendation_id": recs[i],
                "decision": "accepted" if i < 5 else "rejected",
                "operator": f"op{i % 3}",
            },
        )
    client.post("/feedback", json={"recommendation_id": other_model, "decision": "rejected"})

    everything = client.get("/feedback").json()
    assert everything["total"] == 8
    ids = [item["id"] for item in everything["items"]]
    assert ids == sorted(ids)

    page = client.get("/feedback", params={"limit": 3, "offset": 3}).json()
    assert page["total"] == 8 and page["limit"] == 3 and page["offset"] == 3
    assert [item["id"] for item in page["items"]] == ids[3:6]
    assert client.get("/feedback", params={"offset": 100}).json()["items"] == []

    assert client.get("/feedback", params={"tbm_id": "A"}).json()["total"] == 4
    assert client.get("/feedback", params={"decision": "rejected"}).json()["total"] == 3
    assert client.get("/feedback", params={"model_id": "small-replace"}).json()["total"] == 1
    assert client.get("/feedback", params={"operator": "op0"}).json()["total"] == 3
    by_rec = client.get("/feedback", params={"recommendation_id": recs[2]}).json()
    assert by_rec["total"] == 1 and by_rec["items"][0]["operator"] == "op2"
    combined = client.get("/feedback", params={"tbm_id": "A", "decision": "accepted"}).json()
    assert combined["total"] == 2

    first_time = everything["items"][0]["created_at"]
    later = client.get("/feedback", params={"since": first_time}).json()
    assert later["total"] == 8
    assert client.get("/feedback", params={"until": first_time}).json()["total"] == 0
    assert client.get("/feedback", params={"since": "2100-01-01T00:00:00Z"}).json()["total"] == 0


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"limit": 0}, "query.limit"),
        ({"limit": 501}, "query.limit"),
        ({"offset": -1}, "query.offset"),
        ({"decision": "maybe"}, "query.decision"),
        ({"since": "yesterday"}, "query.since"),
        ({"since": "2026-01-01T00:00:00"}, "query.since"),
    ],
)
def test_bad_list_queries_are_422(client, params, field):
    response = client.get("/feedback", params=params)
    assert response.status_code == 422
    assert field in [".".join(str(p) for p in e["loc"]) for e in response.json()["detail"]]


def _seed_feedback(client) -> tuple[str, str]:
    first = _recommend(client, tbm_id="A", stroke=3, blocky_broken=[2])
    second = _recommend(client, tbm_id="B", model="small-replace")
    client.post("/feedback", json={"recommendation_id": first, "decision": "accepted"})
    client.post(
        "/feedback",
        json={
            "recommendation_id": second,
            "decision": "modified",
            "performed": {"replace": [1, 4], "move": []},
            "comment": 'said "no", did two',
        },
    )
    return first, second


def test_export_json_lines(client):
    first, second = _seed_feedback(client)
    response = client.get("/feedback/export", params={"format": "jsonl"})
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("application/x-ndjson")
    rows = [json.loads(line) for line in response.text.splitlines()]
    assert [r["recommendation_id"] for r in rows] == [first, second]
    assert rows[0]["cutter_life"] == [0.5] * SMALL_N
    assert rows[0]["blocky_broken"] == [2] and rows[0]["stroke"] == 3
    assert rows[0]["decision"] == "accepted" and rows[0]["performed_replace"] is None
    assert rows[1]["replace"] == [SMALL_N - 1]
    assert rows[1]["performed_replace"] == [1, 4] and rows[1]["performed_move"] == []
    assert isinstance(rows[1]["baseline_reward"], float)
    filtered = client.get("/feedback/export", params={"format": "jsonl", "tbm_id": "B"})
    assert len(filtered.text.splitlines()) == 1


def test_export_csv(client):
    from app.db.crud import EXPORT_COLUMNS

    first, second = _seed_feedback(client)
    response = client.get("/feedback/export", params={"format": "csv"})
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/csv")
    assert "attachment" in response.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(response.text)))
    assert list(rows[0]) == list(EXPORT_COLUMNS)
    assert [r["recommendation_id"] for r in rows] == [first, second]
    assert json.loads(rows[0]["cutter_life"]) == [0.5] * SMALL_N
    assert rows[1]["comment"] == 'said "no", did two'
    assert json.loads(rows[1]["performed_replace"]) == [1, 4]
    jsonl = client.get("/feedback/export", params={"format": "jsonl"}).text.splitlines()
    assert set(json.loads(jsonl[0])) == set(EXPORT_COLUMNS)


def test_export_of_nothing_and_bad_format(client):
    assert client.get("/feedback/export").text == ""
    lines = client.get("/feedback/export", params={"format": "csv"}).text.splitlines()
    assert len(lines) == 1  # the header
    assert client.get("/feedback/export", params={"format": "xml"}).status_code == 422


def test_previous_state_follows_the_operators_feedback(client):
    from app.db import crud

    rec = _recommend(client, tbm_id="H", model="small-replace")
    database = client.app.state.database
    with database.reading() as session:
        # No feedback: the recommended plan (replace cutter 4) was carried out.
        after = crud.previous_life_after(session, "H", SMALL_N)
        assert after.tolist() == [0.5, 0.5, 0.5, 0.5, 1.0]
    # The route's own way, the database's hot-path read, gives the same.
    assert crud.previous_life_after(database, "H", SMALL_N).tolist() == after.tolist()
    first = client.post("/feedback", json={"recommendation_id": rec, "decision": "rejected"})
    with database.reading() as session:
        assert crud.previous_life_after(session, "H", SMALL_N).tolist() == [0.5] * SMALL_N
    assert crud.previous_life_after(database, "H", SMALL_N).tolist() == [0.5] * SMALL_N
    client.post(
        "/feedback",
        json={
            "recommendation_id": rec,
            "decision": "modified",
            "performed": {"replace": [0], "move": [{"from": 3, "to": 1}]},
            "corrects": first.json()["id"],
        },
    )
    with database.reading() as session:
        assert crud.previous_life_after(session, "H", SMALL_N).tolist() == [
            1.0, 0.5, 0.5, 1.0, 0.5
        ]
        assert crud.previous_life_after(session, "nobody", SMALL_N) is None
        assert crud.previous_life_after(session, "H", 41) is None
    assert crud.previous_life_after(database, "H", SMALL_N).tolist() == [1.0, 0.5, 0.5, 1.0, 0.5]
    assert crud.previous_life_after(database, "nobody", SMALL_N) is None


class TestApiKey:
    @pytest.fixture
    def locked(self, make_client):
        return make_client(api_key=API_KEY)

    def test_writes_need_the_key(self, locked):
        state = {"cutter_life": full_life()}
        assert locked.post("/recommend", json=state).status_code == 401
        assert locked.post("/recommend", json=state, headers={"X-API-Key": "no"}).status_code == 401
        rec = locked.post("/recommend", json=state, headers={"X-API-Key": API_KEY}).json()[
            "recommendation_id"
        ]
        body = {"recommendation_id": rec, "decision": "accepted"}
        missing = locked.post("/feedback", json=body)
        assert missing.status_code == 401
        assert "X-API-Key" in missing.json()["detail"]
        wrong = locked.post("/feedback", json=body, headers={"X-API-Key": "nope"})
        assert wrong.status_code == 401
        unicode = locked.post("/feedback", json=body, headers={"X-API-Key": b"n\xe9"})
        assert unicode.status_code == 401
        assert locked.post("/models/reload").status_code == 401
        assert locked.get("/feedback", headers={"X-API-Key": API_KEY}).json()["total"] == 0
        ok = locked.post("/feedback", json=body, headers={"X-API-Key": API_KEY})
        assert ok.status_code == 201
        reload = locked.post("/models/reload", headers={"X-API-Key": API_KEY})
        assert reload.status_code == 200

    def test_reads_of_names_need_the_key_the_others_stay_open(self, locked):
        for path in ("/feedback", "/feedback/export"):
            assert locked.get(path).status_code == 401
            assert locked.get(path, headers={"X-API-Key": "no"}).status_code == 401
            assert locked.get(path, headers={"X-API-Key": API_KEY}).status_code == 200
        assert locked.get("/models").status_code == 200
        assert locked.post("/evaluate", json={"cutter_life": full_life()}).status_code == 200

    def test_the_key_is_checked_in_constant_time(self, locked, monkeypatch):
        import hmac

        calls = []
        original = hmac.compare_digest

        def spy(a, b):
            calls.append((a, b))
            return original(a, b)

        monkeypatch.setattr(hmac, "compare_digest", spy)
        locked.post("/models/reload", headers={"X-API-Key": "guess"})
        assert calls == [(b"guess", API_KEY.encode())]


def test_previous_state_of_the_stroke_just_before(client):
    """``follows``: the last recommendation counts only when it is the stroke just before (the
    planner reads one stroke's wear from it)."""
    from app.db import crud

    _recommend(client, tbm_id="S", model="small-replace", stroke=4)
    database = client.app.state.database
    assert crud.previous_life_after(database, "S", SMALL_N, follows=5) is not None
    assert crud.previous_life_after(database, "S", SMALL_N, follows=7) is None
    assert crud.previous_life_after(database, "S", SMALL_N) is not None
