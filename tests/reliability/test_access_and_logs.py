"""Access with ``TBM_API_KEY`` and the request log.

- Every route is classified (a new one fails the inventory test until it is): with a key
  configured every write (``POST /recommend`` included) and every read that holds operators'
  names and comments needs one; each is tried with no key, a wrong key and the right key, and
  with each role's key (recommend, operator, reader). A refused request changes nothing.
- Refused alike: a missing, empty, wrong, truncated, extended or case-changed key (401, same
  body). Without a key configured every route is open, the spec declares no key, and the
  start-up log says so.
- Keys are compared with ``hmac.compare_digest`` (spied on), never appear in any log line.
- One JSON line per request on ``app.access`` with the request id (the client's, returned in
  ``X-Request-ID``), the model and the latency; no cutter vector in any line at INFO or above.
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import shutil

import httpx
import pytest
from reliability_support import (
    ACTIVE_ID,
    API_KEY,
    DEFAULT_N,
    SMALL_ID,
    SMALL_N,
    snapshot,
    start_server,
)
from service_fixtures import free_port, stop, wait_ready

# Distinctive values: if a cutter vector were logged, these digits would show up.
MARK = 0.3141592
STATE = [MARK] * (DEFAULT_N - 1) + [0.02]
KEY = {"X-API-Key": API_KEY}
TBM = "TBM-ACCESS"
WRONG_KEYS = {
    "missing": None,
    "empty": "",
    "wrong": "not-the-key",
    "truncated": API_KEY[:-1],
    "extended": API_KEY + "x",
    "case-changed": API_KEY.upper(),
}
ROLE_KEYS = {"recommend": "role-recommend-1", "operator": "role-operator-2",
             "reader": "role-reader-3"}
# Every route, and who may use it with keys configured: None is open to all; otherwise the
# roles whose key opens it (TBM_API_KEY opens everything).
ACCESS: dict[tuple[str, str], frozenset[str] | None] = {
    ("POST", "/recommend"): frozenset({"recommend", "operator"}),
    ("POST", "/feedback"): frozenset({"operator"}),
    ("GET", "/feedback"): frozenset({"operator", "reader"}),
    ("GET", "/feedback/export"): frozenset({"operator", "reader"}),
    ("GET", "/history/recommendations"): frozenset({"operator", "reader"}),
    ("GET", "/history/latest"): frozenset({"operator", "reader"}),
    ("POST", "/models/reload"): frozenset(),
    ("POST", "/evaluate"): None,
    ("GET", "/models"): None,
    ("GET", "/healthz"): None,
    ("GET", "/readyz"): None,
    ("GET", "/history/tbms"): None,
    ("GET", "/history/life"): None,
}
# Not in the spec: the pages (what they show of people is tested below), metrics, the docs.
UNLISTED_OPEN = [("GET", p) for p in ("/", "/ui/history", "/ui/models", "/metrics",
                                      "/openapi.json", "/docs", "/static/js/api.js")]


def _requests(rec_id: str, decision_id: int) -> dict[tuple[str, str], dict]:
    """A request each route answers with success (given the key). The recommendation has a
    decision (``decision_id``), so the feedback corrects it (issue 15: one decision per
    recommendation); :func:`_followed` keeps it pointing at the decision in force."""
    query = {"params": {"tbm_id": TBM}}
    feedback = {"recommendation_id": rec_id, "decision": "accepted", "corrects": decision_id}
    return {
        # Keyed by (tbm_id, stroke): a repeat is the ledger's replay, which needs the key too.
        ("POST", "/recommend"): {"json": {"cutter_life": STATE, "tbm_id": TBM, "stroke": 7}},
        ("POST", "/feedback"): {"json": feedback},
        ("GET", "/feedback"): {},
        ("GET", "/feedback/export"): {},
        ("GET", "/history/recommendations"): {},
        ("GET", "/history/latest"): query,
        ("POST", "/models/reload"): {},
        ("POST", "/evaluate"): {"json": {"cutter_life": STATE}},
        ("GET", "/models"): {},
        ("GET", "/healthz"): {},
        ("GET", "/readyz"): {},
        ("GET", "/history/tbms"): {},
        ("GET", "/history/life"): query,
    }


def _followed(method: str, path: str, kwargs: dict, reply: httpx.Response) -> None:
    """After a stored feedback, the next one corrects it (else it would be a 409)."""
    if (method, path) == ("POST", "/feedback") and reply.status_code == 201:
        kwargs["json"]["corrects"] = reply.json()["id"]


def _spec_operations(client) -> tuple[set, set]:
    spec = client.get("/openapi.json").json()
    operations, declared = set(), set()
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            operations.add((method.upper(), path))
            if any("APIKeyHeader" in req for req in operation.get("security", [])):
                declared.add((method.upper(), path))
                assert "401" in operation["responses"], path
    return operations, declared


def test_every_route_is_classified_and_declares_its_key(make_app):
    client = make_app(api_key=API_KEY)
    operations, declared = _spec_operations(client)
    assert operations == set(ACCESS)
    assert declared == {route for route, roles in ACCESS.items() if roles is not None}
    spec = client.get("/openapi.json").json()
    assert "APIKeyHeader" in spec["components"]["securitySchemes"]


def _seeded(client, headers) -> tuple[str, int]:
    reply = client.post("/recommend", json={"cutter_life": STATE, "tbm_id": TBM}, headers=headers)
    assert reply.status_code == 200, reply.text
    rec_id = reply.json()["recommendation_id"]
    reply = client.post("/feedback", json={"recommendation_id": rec_id, "decision": "rejected",
                                           "operator": "kari", "comment": "secret note"},
                        headers=headers)
    assert reply.status_code == 201, reply.text
    return rec_id, reply.json()["id"]


def test_every_route_with_no_key_a_wrong_key_and_the_right_key(make_app, tmp_path):
    url = f"sqlite:///{tmp_path / 'routes.sqlite'}"
    client = make_app(api_key=API_KEY, database_url=url)
    rec_id, decision_id = _seeded(client, KEY)
    for (method, path), kwargs in _requests(rec_id, decision_id).items():
        keyed = ACCESS[(method, path)] is not None
        for name, key in (("no key", None), ("wrong key", "wrong-" + API_KEY)):
            before = snapshot(url)
            headers = {} if key is None else {"X-API-Key": key}
            reply = client.request(method, path, headers=headers, **kwargs)
            if keyed:
                assert reply.status_code == 401, (method, path, name)
                assert reply.json() == {"detail": "missing or wrong X-API-Key header"}
                assert "kari" not in reply.text and "secret note" not in reply.text
                assert snapshot(url) == before, (method, path, name)
            else:
                assert reply.status_code == 200, (method, path, name, reply.text)
        reply = client.request(method, path, headers=KEY, **kwargs)
        _followed(method, path, kwargs, reply)
        assert reply.status_code in (200, 201), (method, path, reply.text)
    for method, path in UNLISTED_OPEN:
        assert client.request(method, path).status_code == 200, path
    # The history page is open, so it leaves the names and comments out.
    page = client.get("/ui/history").text
    assert rec_id in page and "kari" not in page and "secret note" not in page
    assert 'id="people-hidden"' in page


def test_each_role_key_opens_its_own_part(make_app, tmp_path):
    client = make_app(
        api_key=API_KEY,
        database_url=f"sqlite:///{tmp_path / 'roles.sqlite'}",
        **{f"{role}_key": key for role, key in ROLE_KEYS.items()},
    )
    rec_id, decision_id = _seeded(client, KEY)
    for (method, path), kwargs in _requests(rec_id, decision_id).items():
        roles = ACCESS[(method, path)]
        for role, key in ROLE_KEYS.items():
            reply = client.request(method, path, headers={"X-API-Key": key}, **kwargs)
            _followed(method, path, kwargs, reply)
            allowed = roles is None or role in roles
            assert (reply.status_code != 401) == allowed, (method, path, role, reply.status_code)
            assert reply.status_code < 300 or not allowed, (method, path, role, reply.text)


def test_a_role_key_without_the_api_key_is_refused_at_start(rel_models, tmp_path):
    from app.core.config import Settings

    with pytest.raises(ValueError, match="TBM_READER_KEY needs TBM_API_KEY"):
        Settings(models_dir=rel_models, reader_key="r")


def test_without_a_key_everything_is_open_and_the_log_says_so(make_app, tmp_path, caplog):
    with caplog.at_level(logging.WARNING, logger="app"):
        client = make_app(database_url=f"sqlite:///{tmp_path / 'open.sqlite'}")
    assert any("TBM_API_KEY is not set: every route is open" in r.getMessage()
               for r in caplog.records)
    operations, declared = _spec_operations(client)
    assert operations == set(ACCESS) and declared == set()
    assert "securitySchemes" not in client.get("/openapi.json").json()["components"]
    rec_id, decision_id = _seeded(client, {})
    for (method, path), kwargs in _requests(rec_id, decision_id).items():
        reply = client.request(method, path, **kwargs)
        _followed(method, path, kwargs, reply)
        assert reply.status_code in (200, 201), (method, path, reply.text)
    page = client.get("/ui/history").text
    assert "kari" in page and "secret note" in page and 'id="people-hidden"' not in page


def test_write_endpoints_refuse_without_the_key(make_app, rel_models, tmp_path, monkeypatch):
    models = tmp_path / "models"
    shutil.copytree(rel_models, models)
    url = f"sqlite:///{tmp_path / 'keyed.sqlite'}"
    client = make_app(api_key=API_KEY, models_dir=models, database_url=url)
    rec_id = client.post("/recommend", json={"cutter_life": STATE},
                         headers=KEY).json()["recommendation_id"]
    first = client.post("/feedback", json={"recommendation_id": rec_id, "decision": "rejected"},
                        headers={"X-API-Key": API_KEY}).json()
    # A new model appears on disk; a refused reload must not load it.
    shutil.copytree(models / SMALL_ID, models / "late")
    manifest = json.loads((models / "late" / "manifest.json").read_text())
    manifest["model_id"] = "late"
    (models / "late" / "manifest.json").write_text(json.dumps(manifest))

    compared: list[tuple[bytes, bytes]] = []
    real_compare = hmac.compare_digest

    def spy(a, b):
        compared.append((a, b))
        return real_compare(a, b)

    monkeypatch.setattr(hmac, "compare_digest", spy)
    before = snapshot(url)
    tried = 0
    keyed = {route: kwargs for route, kwargs in _requests(rec_id, first["id"]).items()
             if ACCESS[route] is not None}
    for (method, path), kwargs in keyed.items():
        for name, key in WRONG_KEYS.items():
            headers = {} if key is None else {"X-API-Key": key}
            reply = client.request(method, path, headers=headers, **kwargs)
            tried += 1
            assert reply.status_code == 401, (path, name)
            assert reply.json() == {"detail": "missing or wrong X-API-Key header"}
            assert reply.headers["www-authenticate"] == "X-API-Key"
    assert snapshot(url) == before
    assert "late" not in {m["id"] for m in client.get("/models").json()["models"]}
    # Every key that was sent went through the constant-time comparison (a missing or empty
    # header has nothing to compare: FastAPI's APIKeyHeader gives None for both).
    sent = [k.encode() for k in WRONG_KEYS.values() if k]
    assert [a for a, _ in compared] == sent * len(keyed)
    assert all(b == API_KEY.encode() for _, b in compared)

    compared.clear()
    ok = {"X-API-Key": API_KEY}
    # One decision per recommendation (issue 15): this one corrects the first.
    reply = client.post("/feedback", json={"recommendation_id": rec_id, "decision": "accepted",
                                           "corrects": first["id"]}, headers=ok)
    assert reply.status_code == 201
    assert client.post("/models/reload", headers=ok).status_code == 200
    assert "late" in {m["id"] for m in client.get("/models").json()["models"]}
    assert len(compared) == 2
    assert client.post("/evaluate", json={"cutter_life": STATE}).status_code == 200


def test_the_page_asks_for_the_key_only_when_one_is_set(make_app, tmp_path):
    keyed = make_app(api_key=API_KEY).get("/")
    assert keyed.status_code == 200
    assert 'id="api-key"' in keyed.text and 'type="password"' in keyed.text
    assert '"api_key_required": true' in keyed.text
    assert API_KEY not in keyed.text
    open_page = make_app(database_url=f"sqlite:///{tmp_path / 'open.sqlite'}").get("/")
    assert 'id="api-key"' not in open_page.text


def _access_lines(capture) -> list[dict]:
    return [r.fields for r in capture.records if r.name == "app.access"]


def test_keys_are_never_logged(make_app, log_capture):
    client = make_app(api_key=API_KEY)
    rec_id = client.post("/recommend", json={"cutter_life": STATE},
                         headers=KEY).json()["recommendation_id"]
    for key in (API_KEY, "wrong-" + API_KEY, API_KEY[:-1]):
        for path, kwargs in (
            ("/feedback", {"json": {"recommendation_id": rec_id, "decision": "accepted"}}),
            ("/models/reload", {}),
            ("/recommend", {"json": {"cutter_life": STATE}}),
        ):
            client.post(path, headers={"X-API-Key": key}, **kwargs)
    text = "\n".join(log_capture.lines) + repr([r.__dict__ for r in log_capture.records])
    assert len(_access_lines(log_capture)) == 10
    assert API_KEY[:-1] not in text


def test_one_json_line_per_request_with_id_model_and_latency(make_app, log_capture):
    client = make_app()
    access = logging.getLogger("app.access")
    cases = [
        ("POST", "/recommend", {"json": {"cutter_life": STATE}}, ACTIVE_ID, 200),
        ("POST", "/recommend", {"json": {"cutter_life": [1.0] * SMALL_N, "model": SMALL_ID}},
         SMALL_ID, 200),
        ("POST", "/evaluate", {"json": {"cutter_life": STATE, "replace": [1]}}, ACTIVE_ID, 200),
        ("POST", "/recommend", {"json": {"cutter_life": [MARK] * 3}}, ACTIVE_ID, 422),
        ("GET", "/healthz", {}, None, 200),
        ("GET", "/nowhere", {}, None, 404),
    ]
    for i, (method, path, kwargs, model, status) in enumerate(cases):
        start = len(log_capture.records)
        reply = client.request(method, path, headers={"X-Request-ID": f"req-{i}"}, **kwargs)
        assert reply.status_code == status
        assert reply.headers["x-request-id"] == f"req-{i}"
        lines = [r for r in log_capture.records[start:] if r.name == "app.access"]
        assert len(lines) == 1, path
        fields = lines[0].fields
        assert fields["request_id"] == f"req-{i}"
        assert (fields["method"], fields["path"], fields["status"]) == (method, path, status)
        assert fields["model_id"] == model
        assert isinstance(fields["latency_ms"], float) and fields["latency_ms"] >= 0
        line = json.loads(access.handlers[0].format(lines[0]))
        assert line["request_id"] == f"req-{i}" and line["level"] == "info"
    rec_id = client.post("/recommend", json={"cutter_life": [1.0] * SMALL_N, "model": SMALL_ID})
    client.post("/feedback", json={"recommendation_id": rec_id.json()["recommendation_id"],
                                   "decision": "accepted"})
    assert _access_lines(log_capture)[-1]["model_id"] == SMALL_ID
    # Nothing at INFO or above carries a cutter vector.
    loud = [line for r, line in zip(log_capture.records, log_capture.lines, strict=True)
            if r.levelno >= logging.INFO]
    assert loud and not any(str(MARK) in line for line in loud)


@pytest.mark.parametrize("given", ["has spaces", "x" * 129, "quote\"d", "ü-umlaut"])
def test_an_unsafe_request_id_is_replaced(make_app, log_capture, given):
    client = make_app()
    reply = client.get("/healthz", headers={"X-Request-ID": given.encode("utf-8")})
    returned = reply.headers["x-request-id"]
    assert returned != given and re.fullmatch(r"[0-9a-f]{32}", returned)
    assert _access_lines(log_capture)[-1]["request_id"] == returned


def test_real_uvicorn_writes_one_line_per_request_and_no_key(rel_models, tmp_path, figures):
    """The same through uvicorn's own logging set-up, on the log stream an operator sees."""
    port = free_port()
    log_path = tmp_path / "server.log"
    url = f"sqlite:///{tmp_path / 'real.sqlite'}"
    # As `make run` and the Dockerfile start it: with uvicorn's own access log switched on.
    server = start_server(port, url, rel_models, log_path, uvicorn_args=(), TBM_API_KEY=API_KEY)
    sent = []
    try:
        wait_ready(port, server)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as http:
            for i in range(20):
                rid = f"load-{i}"
                reply = http.post("/recommend", json={"cutter_life": STATE, "tbm_id": "T1"},
                                  headers={"X-Request-ID": rid, **KEY})
                sent.append(rid)
                assert reply.headers["x-request-id"] == rid
                key = API_KEY if i % 2 else "wrong-" + API_KEY[:8]
                reply = http.post(
                    "/feedback",
                    json={"recommendation_id": reply.json()["recommendation_id"],
                          "decision": "accepted"},
                    headers={"X-API-Key": key, "X-Request-ID": rid + "-fb"},
                )
                assert reply.status_code == (201 if i % 2 else 401)
                sent.append(rid + "-fb")
    finally:
        stop(server)
    text = log_path.read_text()
    access = [json.loads(line) for line in text.splitlines() if '"app.access"' in line]
    ours = [a for a in access if a["path"] != "/readyz"]
    assert [a["request_id"] for a in ours] == sent
    # uvicorn's text line ('"POST /recommend HTTP/1.1" 200') would be a second one per request.
    assert "HTTP/1.1" not in text
    # A refused feedback never reached the recommendation, so it names no model.
    assert [a["model_id"] for a in ours] == [
        ACTIVE_ID if a["path"] == "/recommend" or a["status"] == 201 else None for a in ours
    ]
    assert {a["status"] for a in ours} == {200, 201, 401}
    assert API_KEY not in text and API_KEY[:8] not in text
    assert str(MARK) not in text
    figures("request_log", {"requests": len(sent), "access_lines": len(ours),
                            "key_in_log": API_KEY in text})
