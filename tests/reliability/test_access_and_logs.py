"""Access with ``TBM_API_KEY`` and the request log.

- Every route that changes state except ``/recommend`` (open by design, issue 4) needs the key:
  refused with 401 for a missing, empty, wrong, truncated, extended or case-changed key, and a
  refused request changes nothing. A new write route fails the inventory test until classified.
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

KEYED_WRITES = {("POST", "/feedback"), ("POST", "/models/reload")}
OPEN_POSTS = {("POST", "/recommend"), ("POST", "/evaluate")}
# Distinctive values: if a cutter vector were logged, these digits would show up.
MARK = 0.3141592
STATE = [MARK] * (DEFAULT_N - 1) + [0.02]
WRONG_KEYS = {
    "missing": None,
    "empty": "",
    "wrong": "not-the-key",
    "truncated": API_KEY[:-1],
    "extended": API_KEY + "x",
    "case-changed": API_KEY.upper(),
}


def test_every_state_changing_route_is_classified(make_app):
    """From the OpenAPI spec: every non-GET operation is either keyed or known to be open, the
    keyed ones declare the key, and without a key they refuse while the open ones answer."""
    client = make_app(api_key=API_KEY)
    spec = client.get("/openapi.json").json()
    non_get, declared = set(), set()
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            if method in ("get", "head", "options", "parameters"):
                continue
            non_get.add((method.upper(), path))
            if any("APIKeyHeader" in req for req in operation.get("security", [])):
                declared.add((method.upper(), path))
    assert non_get == KEYED_WRITES | OPEN_POSTS
    assert declared == KEYED_WRITES
    rec = client.post("/recommend", json={"cutter_life": STATE})
    assert rec.status_code == 200
    assert client.post("/evaluate", json={"cutter_life": STATE}).status_code == 200
    for method, path in KEYED_WRITES:
        kwargs = _write_requests(rec.json()["recommendation_id"])[(method, path)]
        assert client.request(method, path, **kwargs).status_code == 401


def _write_requests(rec_id: str) -> dict[tuple[str, str], dict]:
    return {
        ("POST", "/feedback"): {"json": {"recommendation_id": rec_id, "decision": "accepted"}},
        ("POST", "/models/reload"): {},
    }


def test_write_endpoints_refuse_without_the_key(make_app, rel_models, tmp_path, monkeypatch):
    models = tmp_path / "models"
    shutil.copytree(rel_models, models)
    url = f"sqlite:///{tmp_path / 'keyed.sqlite'}"
    client = make_app(api_key=API_KEY, models_dir=models, database_url=url)
    rec_id = client.post("/recommend", json={"cutter_life": STATE}).json()["recommendation_id"]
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
    for (method, path), kwargs in _write_requests(rec_id).items():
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
    assert [a for a, _ in compared] == sent * len(KEYED_WRITES)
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
    # Reads and /recommend stay open.
    assert client.get("/feedback").status_code == 200
    assert client.post("/recommend", json={"cutter_life": STATE}).status_code == 200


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
    rec_id = client.post("/recommend", json={"cutter_life": STATE}).json()["recommendation_id"]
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
                                  headers={"X-Request-ID": rid})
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
