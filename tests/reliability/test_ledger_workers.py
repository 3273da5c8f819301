"""No (tbm_id, stroke) is ever stored twice (issue 15): 16 clients against one uvicorn with 2
worker processes, on SQLite and PostgreSQL. Every client streams the same machines' strokes in
order, so each key arrives 16 times from both workers at once; on every third stroke half the
clients send another body. Per key exactly one row is stored, every 200 carries its id, and
every 409 names it. The service runs with TBM_API_KEY, as a shared one does: every stroke
carries the key, and a stroke without it is refused before the ledger and stores nothing."""

from __future__ import annotations

import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
from reliability_support import API_KEY, SMALL_ID, SMALL_N, start_server
from service_fixtures import free_port, stop, wait_ready
from sqlalchemy import create_engine, text

CLIENTS = 16
MACHINES = 3
STROKES = 12
KEY = {"X-API-Key": API_KEY}


def _body(machine: int, stroke: int, client: int) -> dict:
    # Every third stroke is contested: the odd clients report another state for it.
    life = 0.4 if stroke % 3 == 0 and client % 2 else 0.5
    return {"cutter_life": [life] * SMALL_N, "model": SMALL_ID, "tbm_id": f"W-{machine}",
            "stroke": stroke, "penetration": 4.0 + stroke / 10}


def _wait_for_workers(log: Path, workers: int, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.read_text(errors="replace").count("Application startup complete") >= workers:
            return
        time.sleep(0.2)
    raise AssertionError(f"{workers} workers did not start: {log.read_text()[-2000:]}")


def test_two_workers_never_store_a_key_twice(rel_models, backend_url, tmp_path, figures):
    port = free_port()
    log = tmp_path / "server.log"
    server = start_server(
        port, backend_url, rel_models, log, uvicorn_args=("--no-access-log", "--workers", "2"),
        TBM_API_KEY=API_KEY,
    )
    answers: list[tuple[int, int, int, int, str, bool]] = []
    try:
        wait_ready(port, server)
        _wait_for_workers(log, 2)

        def stream(client: int) -> list[tuple[int, int, int, int, str, bool]]:
            seen = []
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30.0) as http:
                # Without the key: refused, whichever worker answers, and nothing is stored.
                refused = http.post("/recommend", json=_body(client % MACHINES, 0, client))
                assert refused.status_code == 401, refused.text
                http.headers.update(KEY)
                for stroke in range(STROKES):
                    for machine in range(MACHINES):
                        reply = http.post("/recommend", json=_body(machine, stroke, client))
                        body = reply.json()
                        seen.append((client, machine, stroke, reply.status_code,
                                     body.get("recommendation_id", repr(body)),
                                     reply.headers.get("Idempotent-Replayed") == "true"))
            return seen

        with ThreadPoolExecutor(max_workers=CLIENTS) as pool:
            for seen in pool.map(stream, range(CLIENTS)):
                answers += seen
    finally:
        stop(server)

    assert len(answers) == CLIENTS * MACHINES * STROKES
    statuses = {status for *_, status, _, _ in answers}
    assert statuses <= {200, 409}, [a for a in answers if a[3] not in (200, 409)][:5]
    by_key: dict[tuple[int, int], set[str]] = defaultdict(set)
    for _, machine, stroke, _, rec_id, _ in answers:
        by_key[(machine, stroke)].add(rec_id)
    # One recommendation per key, whoever answered: the 200s carry it and the 409s name it.
    assert {key: len(ids) for key, ids in by_key.items() if len(ids) != 1} == {}
    # Uncontested strokes are never refused (a client's earlier strokes are always stored
    # before its next), and all but one of each key's 200s are replays.
    assert all(a[3] == 200 for a in answers if a[2] % 3)
    fresh = [a for a in answers if a[3] == 200 and not a[5]]
    assert len(fresh) == MACHINES * STROKES

    engine = create_engine(backend_url)
    try:
        with engine.connect() as conn:
            rows = conn.execute(
                text("SELECT tbm_id, stroke, id, penetration FROM recommendations")
            ).all()
    finally:
        engine.dispose()
    assert len(rows) == MACHINES * STROKES
    assert {(r.tbm_id, r.stroke) for r in rows} == {
        (f"W-{m}", s) for m in range(MACHINES) for s in range(STROKES)
    }
    assert {(int(r.tbm_id[2:]), r.stroke): {r.id} for r in rows} == dict(by_key)
    assert all(r.penetration == 4.0 + r.stroke / 10 for r in rows)
    contested = [a for a in answers if a[2] % 3 == 0]
    figures(
        f"ledger_workers_{engine.dialect.name}",
        {
            "requests": len(answers),
            "keys": len(rows),
            "replays": sum(a[5] for a in answers),
            "conflicts": sum(a[3] == 409 for a in answers),
            "contested_requests": len(contested),
        },
    )
