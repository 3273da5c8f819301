"""Hand-written hostile input, on SQLite and PostgreSQL: no 500, each refusal names the field
(422) or the limit (413), and no stored row changes; odd but valid text is stored exactly.

The property-based side (every endpoint from the OpenAPI spec, and a recommendation id carried
from ``POST /recommend`` into ``POST /feedback``) is in ``test_stateful_schemathesis.py``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import pytest
from reliability_support import API_KEY, DEFAULT_N, SMALL_ID, SMALL_N, snapshot

KEY = {"X-API-Key": API_KEY}
MIB = 1 << 20


def _nested(depth: int, leaf: str = "0.5") -> str:
    return "[" * depth + leaf + "]" * depth


def _json(body: object) -> dict:
    return {"content": json.dumps(body).encode(), "headers": {"content-type": "application/json"}}


def _raw(text: str | bytes, content_type: str | None = "application/json") -> dict:
    data = text.encode() if isinstance(text, str) else text
    return {"content": data, "headers": {"content-type": content_type} if content_type else {}}


def _life(n: int, **at: float) -> list[float]:
    life = [0.8] * n
    for k, v in at.items():
        life[int(k[1:])] = v
    return life


REC, EVAL, FB = "/recommend", "/evaluate", "/feedback"
Case = tuple[str, str, str, dict, int, "str | None"]


def _cases(rec: str, small_rec: str) -> list[Case]:
    """(label, method, path, request kwargs, status, field the 422 message starts with)."""
    cases: list[Case] = []

    def post(label: str, path: str, kwargs: dict, status: int, field: str | None) -> None:
        cases.append((label, "POST", path, kwargs, status, field))

    def get(label: str, path: str, status: int, field: str | None) -> None:
        cases.append((label, "GET", path, {}, status, field))

    full = _life(DEFAULT_N)
    good_fb = {"recommendation_id": rec, "decision": "accepted"}
    # Huge bodies: declared length and chunked, on every body-taking endpoint.
    pad = " " * (2 * MIB)
    for path in (REC, EVAL, FB):
        post(f"2 MiB body {path}", path, _raw('{"x": 1}' + pad), 413, None)

    def chunks() -> Iterator[bytes]:
        yield b'{"cutter_life": ['
        for _ in range(24):
            yield b"0.5, " * 13000

    post("chunked 1.5 MiB", REC, {"content": chunks()}, 413, None)
    post("comment too long", FB, _json({**good_fb, "comment": "x" * 2001}), 422, "comment")
    # Deeply nested JSON, as the whole body and inside a field. Past Python's recursion limit
    # the parser gives up and the whole body is named.
    for depth in (10, 100, 1000, 100_000, 400_000):
        deep = depth >= 1000
        post(f"nested {depth} body", REC, _raw(_nested(depth)), 422, "body")
        inner = '{"cutter_life": ' + _nested(depth) + "}"
        post(f"nested {depth} field", REC, _raw(inner), 422, "body" if deep else "cutter_life")
        comment = json.dumps(good_fb)[:-1] + ', "comment": ' + _nested(depth, '"x"') + "}"
        post(f"nested {depth} comment", FB, _raw(comment), 422, "body" if deep else "comment")
    # Wrong content types with a body that would be valid JSON.
    valid = {REC: {"cutter_life": full}, EVAL: {"cutter_life": full}, FB: good_fb}
    for path, body in valid.items():
        for ctype in ("text/plain", "application/x-www-form-urlencoded", "application/xml",
                      "multipart/form-data; boundary=xyz", None):
            post(f"content-type {ctype} {path}", path, _raw(json.dumps(body), ctype), 422, "body")
        post(f"form data {path}", path, {"data": {"cutter_life": "1"}}, 422, "body")
        post(f"not JSON {path}", path, _raw("cutter_life=1&x=2"), 422, "body")
        post(f"not UTF-8 {path}", path, _raw(b'{"cutter_life": "\xff\xfe"}'), 422, "body")
        for top in ("[]", '"text"', "42", "null", "true"):
            post(f"top-level {top} {path}", path, _raw(top), 422, "body")
    # Unicode that cannot be stored, SQL where only an id fits.
    for field, value in (("comment", "\ud800 lone surrogate"), ("comment", "nul\u0000byte"),
                         ("operator", "a\u0000b")):
        post(f"{field} {value!r}", FB, _raw(json.dumps({**good_fb, field: value})), 422, field)
    post("tbm_id NUL", REC, _json({"cutter_life": full, "tbm_id": "a\u0000"}), 422, "tbm_id")
    surrogate = json.dumps({"cutter_life": full, "tbm_id": "SURROGATE"})
    post("tbm_id surrogate", REC, _raw(surrogate.replace("SURROGATE", "\\udc00")), 422, "tbm_id")
    for sql in ("' OR '1'='1", "x'; DROP TABLE feedback; --", "1; DELETE FROM recommendations"):
        # Not a UUID (the schema's format): refused before any lookup.
        post(f"sql rec id {sql}", FB, _json({**good_fb, "recommendation_id": sql}), 422,
             "recommendation_id")
        post(f"sql model {sql}", REC, _json({"cutter_life": full, "model": sql}), 422, "model")
        get(f"sql history {sql}", f"/history/latest?tbm_id={sql}", 404, None)
    get("NUL in query", "/feedback?operator=%00", 422, "operator")
    # Negative and huge indices and numbers.
    for bad in (-1, DEFAULT_N, 1024, 10**30, 2**63):
        post(f"blocky_broken {bad}", REC, _json({"cutter_life": full, "blocky_broken": [bad]}),
             422, "blocky_broken.0")
        post(f"replace {bad}", EVAL, _json({"cutter_life": full, "replace": [bad]}),
             422, "replace")
        post(f"move from {bad}", EVAL,
             _json({"cutter_life": full, "move": [{"from": bad, "to": 0}]}), 422, "move")
        performed = {"replace": [bad], "move": []}
        post(f"performed replace {bad}", FB,
             _json({**good_fb, "decision": "modified", "performed": performed}),
             422, "performed.replace")
    post("move outward", EVAL, _json({"cutter_life": full, "move": [{"from": 1, "to": 3}]}),
         422, "move")
    both = {"cutter_life": full, "replace": [5], "move": [{"from": 5, "to": 2}]}
    post("replaced and moved", EVAL, _json(both), 422, "move")
    post("blocky twice", REC, _json({"cutter_life": full, "blocky_broken": [3, 3]}),
         422, "blocky_broken")
    for stroke in (-1, 10**10, 10**30, 1.5, "ten"):
        post(f"stroke {stroke}", REC, _json({"cutter_life": full, "stroke": stroke}),
             422, "stroke")
    for query, field in (("limit=-1", "limit"), ("limit=0", "limit"), ("limit=501", "limit"),
                         (f"limit={10**30}", "limit"), ("offset=-1", "offset"),
                         (f"offset={10**30}", "offset"), ("limit=abc", "limit"),
                         ("since=yesterday", "since"), ("since=2026-01-01T00:00:00", "since"),
                         ("decision=maybe", "decision")):
        get(f"GET /feedback?{query}", f"/feedback?{query}", 422, field)
    for query in ("limit=-1", f"limit={10**30}", "limit=0"):
        get(f"history {query}", f"/history/recommendations?{query}", 422, "limit")
        get(f"life {query}", f"/history/life?tbm_id=T&{query}", 422, "limit")
    # Vectors of the wrong length for the active model and for a named one, and bad values.
    for n in (0, 1, 2, DEFAULT_N - 1, DEFAULT_N + 1, 1024, 1025):
        post(f"length {n}", REC, _json({"cutter_life": [0.5] * n}), 422, "cutter_life")
        post(f"evaluate length {n}", EVAL, _json({"cutter_life": [0.5] * n}), 422, "cutter_life")
    for n in (SMALL_N - 1, SMALL_N + 1, DEFAULT_N):
        post(f"{SMALL_ID} length {n}", REC, _json({"cutter_life": [0.5] * n, "model": SMALL_ID}),
             422, "cutter_life")
    rest = ", ".join(["0.5"] * (DEFAULT_N - 1))
    for token in ("NaN", "Infinity", "-Infinity", "1e309", "-0.1", "1.0000001", "null", "[]",
                  "{}", '"abc"'):
        body = '{"cutter_life": [' + token + ", " + rest + "]}"
        post(f"value {token}", REC, _raw(body), 422, "cutter_life.0")
    post("unknown model", REC, _json({"cutter_life": full, "model": "nope"}), 404, None)
    post("typo field", REC, _json({"cutter_life": full, "blocky_brokn": []}), 422, "blocky_brokn")
    post("missing field", REC, _json({"tbm_id": "T"}), 422, "cutter_life")
    post("bad decision", FB, _json({**good_fb, "decision": "yes"}), 422, "decision")
    post("modified without plan", FB, _json({**good_fb, "decision": "modified"}), 422, "performed")
    post("accepted with plan", FB, _json({**good_fb, "performed": {"replace": [1]}}),
         422, "performed")
    other_site = {"recommendation_id": small_rec, "decision": "modified",
                  "performed": {"replace": [SMALL_N]}}
    post("plan for other site", FB, _json(other_site), 422, "performed.replace")
    post("rec id too long", FB, _json({**good_fb, "recommendation_id": "r" * 65}),
         422, "recommendation_id")
    unknown = "00000000-0000-4000-8000-000000000000"
    post("unknown rec id", FB, _json({**good_fb, "recommendation_id": unknown}), 404, None)
    post("rec id not a UUID", FB, _json({**good_fb, "recommendation_id": "r"}), 422,
         "recommendation_id")
    get("GET on POST route", REC, 405, None)
    post("POST on GET route", "/healthz", {}, 405, None)
    return cases


@pytest.fixture
def seeded(make_app, backend_url):
    client = make_app(database_url=backend_url, api_key=API_KEY)
    rec = client.post("/recommend", json={"cutter_life": _life(DEFAULT_N, c3=0.0), "tbm_id": "T"},
                      headers=KEY)
    small = client.post("/recommend", json={"cutter_life": _life(SMALL_N), "model": SMALL_ID},
                        headers=KEY)
    rec_id, small_id = rec.json()["recommendation_id"], small.json()["recommendation_id"]
    accepted = {"recommendation_id": rec_id, "decision": "accepted", "operator": "A",
                "comment": "ok"}
    first = client.post("/feedback", json=accepted, headers=KEY)
    assert first.status_code == 201
    # One decision per recommendation (issue 15): the second one corrects the first.
    second = {"recommendation_id": rec_id, "decision": "modified", "performed": {"replace": [3]},
              "corrects": first.json()["id"]}
    assert client.post("/feedback", json=second, headers=KEY).status_code == 201
    return client, backend_url, rec_id, small_id


def test_hostile_input_is_refused_and_changes_nothing(seeded, figures):
    client, url, rec_id, small_id = seeded
    before = snapshot(url)
    assert len(before["recommendations"]) == 2 and len(before["feedback"]) == 2
    tried, statuses, wrong = 0, {}, []
    for label, method, path, kwargs, status, field in _cases(rec_id, small_id):
        headers = {**KEY, **kwargs.pop("headers", {})}
        reply = client.request(method, path, headers=headers, **kwargs)
        tried += 1
        statuses[reply.status_code] = statuses.get(reply.status_code, 0) + 1
        problem = None
        if reply.status_code != status:
            problem = f"status {reply.status_code}, expected {status}: {reply.text[:200]}"
        elif status == 422 and not reply.json()["message"].startswith(f"{field}"):
            problem = f"message does not name {field}: {reply.json()['message'][:200]}"
        elif status == 413 and "TBM_MAX_BODY_BYTES" not in reply.json()["detail"]:
            problem = f"413 does not name the limit: {reply.text[:200]}"
        if problem:
            wrong.append(f"{label}: {problem}")
    assert wrong == []
    assert 500 not in statuses
    # SQL in a filter is a value, not SQL: nothing matches it.
    listing = client.get("/feedback", params={"operator": "' OR '1'='1"}, headers=KEY)
    assert listing.status_code == 200 and listing.json()["total"] == 0
    assert snapshot(url) == before
    backend = "sqlite" if url.startswith("sqlite") else "postgresql"
    figures(f"bad_input_{backend}", {"inputs_tried": tried, "statuses": statuses,
                                     "server_errors": statuses.get(500, 0),
                                     "rows_changed": 0 if snapshot(url) == before else None})


ODD_TEXT = [
    "emoji 🛠️⚙️ and flags 🇳🇴",
    "RTL עברית العربية, combining e\u0301, zero-width\u200bjoiner\u200d",
    "'; DROP TABLE feedback; --",
    "Robert'); DELETE FROM recommendations WHERE ('1'='1",
    "<script>alert(1)</script> & \"quotes\" \\ backslash",
    "€" * 2000,
    "line\nbreaks\r\nand\ttabs",
]


def test_odd_but_valid_text_is_stored_exactly(seeded):
    client, url, rec_id, _ = seeded
    before = snapshot(url)
    sent = []
    # One decision per recommendation (issue 15): each one corrects the one before.
    listed = client.get("/feedback", params={"recommendation_id": rec_id}, headers=KEY)
    current = listed.json()["items"][-1]
    for i, text in enumerate(ODD_TEXT):
        operator = text[:200]
        body = {"recommendation_id": rec_id, "decision": "rejected", "operator": operator,
                "comment": text, "corrects": current["id"]}
        reply = client.post("/feedback", json=body, headers=KEY)
        assert reply.status_code == 201, reply.text
        assert reply.json()["comment"] == text
        current = reply.json()
        sent.append((reply.json()["id"], operator, text))
        tbm = f"T-{i}-{text[:100]}"
        reply = client.post("/recommend", json={"cutter_life": _life(DEFAULT_N), "tbm_id": tbm},
                            headers=KEY)
        assert reply.status_code == 200 and reply.json()["tbm_id"] == tbm
        latest = client.get("/history/latest", params={"tbm_id": tbm}, headers=KEY)
        assert latest.json()["tbm_id"] == tbm
    after = snapshot(url)
    # The rows stored before are untouched; the new ones hold exactly what was sent.
    assert after["feedback"][: len(before["feedback"])] == before["feedback"]
    assert set(before["recommendations"]) <= set(after["recommendations"])
    assert len(after["recommendations"]) == len(before["recommendations"]) + len(ODD_TEXT)
    for fid, operator, text in sent:
        found = client.get("/feedback", params={"operator": operator}, headers=KEY).json()["items"]
        assert [(f["id"], f["comment"]) for f in found] == [(fid, text)]


def test_the_body_limit_is_a_setting(make_app, tmp_path):
    client = make_app(database_url=f"sqlite:///{tmp_path / 'limit.sqlite'}", max_body_bytes=4096)
    body = json.dumps({"cutter_life": [0.5] * DEFAULT_N}).encode()
    exact = body + b" " * (4096 - len(body))
    assert client.post("/recommend", content=exact,
                       headers={"content-type": "application/json"}).status_code == 200
    over = client.post("/recommend", content=exact + b" ",
                       headers={"content-type": "application/json"})
    assert over.status_code == 413
    assert len(over.headers["x-request-id"]) == 32  # logged and answered like any request
    assert over.json()["detail"] == "request body is larger than 4096 bytes (TBM_MAX_BODY_BYTES)"
    chunked = client.post("/recommend", content=iter([exact, b" "]),
                          headers={"content-type": "application/json"})
    assert chunked.status_code == 413
    spec = client.get("/openapi.json").json()
    for path in ("/recommend", "/evaluate", "/feedback"):
        assert "413" in spec["paths"][path]["post"]["responses"]
