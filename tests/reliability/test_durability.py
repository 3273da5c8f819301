"""Acknowledged writes survive a server process killed with SIGKILL mid-run.

Two uvicorn processes serve one database (a SQLite file in WAL mode, or PostgreSQL). Four
writer processes (``feedback_writer.py``) ask for recommendations and record feedback on them
round-robin over both servers. Once writes are flowing, one server is SIGKILLed (no shutdown,
no flush) and started again on the same port while the writers go on. Afterwards every
recommendation and feedback a writer was told was stored must be in the database with what was
sent, and SQLite must pass ``PRAGMA integrity_check``.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from reliability_support import DEFAULT_N, start_server
from service_fixtures import free_port, stop, wait_ready
from sqlalchemy import create_engine, text

WRITER = Path(__file__).with_name("feedback_writer.py")
WRITERS = 4
# Bounds only: the writers stop once enough writes went through after the restart.
WRITE_SECONDS = 60.0
MAX_OPS = 400
ACKS_BEFORE_KILL = 40
ACKS_AFTER_RESTART = 40


def _acks(files: list[Path]) -> list[dict]:
    lines = []
    for path in files:
        if path.exists():
            lines += [json.loads(line) for line in path.read_text().splitlines() if line]
    return lines


def _wait_for_acks(files: list[Path], count: int, timeout: float, after: float = 0.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sum(a["kind"] == "feedback" and a["t"] > after for a in _acks(files)) >= count:
            return
        time.sleep(0.1)
    raise AssertionError(f"fewer than {count} feedback writes acknowledged in {timeout} s")


def _stored(url: str) -> tuple[dict[str, list[float]], dict[int, tuple[str, str]]]:
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            recs = {
                rid: (json.loads(life) if isinstance(life, str) else life)
                for rid, life in conn.execute(text("SELECT id, cutter_life FROM recommendations"))
            }
            feedback = {
                fid: (rid, comment)
                for fid, rid, comment in conn.execute(
                    text("SELECT id, recommendation_id, comment FROM feedback")
                )
            }
    finally:
        engine.dispose()
    return recs, feedback


def test_acknowledged_writes_survive_sigkill_of_a_server(
    backend_url, rel_models, tmp_path, figures
):
    models = rel_models
    ports = [free_port(), free_port()]
    logs = [tmp_path / f"server-{port}.log" for port in ports]
    servers = [start_server(port, backend_url, models, logs[i]) for i, port in enumerate(ports)]
    writers: list[subprocess.Popen] = []
    out = [tmp_path / f"writer-{i}.jsonl" for i in range(WRITERS)]
    stop_file = tmp_path / "STOP"
    killed_at = restarted_at = None
    try:
        for port, server in zip(ports, servers, strict=True):
            wait_ready(port, server)
        for i in range(WRITERS):
            writers.append(
                subprocess.Popen(
                    [sys.executable, str(WRITER), "--ports", ",".join(map(str, ports)),
                     "--writer", str(i), "--seconds", str(WRITE_SECONDS),
                     "--max-ops", str(MAX_OPS), "--n-cutters", str(DEFAULT_N),
                     "--stop-file", str(stop_file), "--out", str(out[i])],
                )
            )
        _wait_for_acks(out, ACKS_BEFORE_KILL, timeout=30)
        victim = servers[0]
        os.kill(victim.pid, signal.SIGKILL)
        victim.wait(timeout=10)
        killed_at = time.time()
        assert victim.returncode == -signal.SIGKILL
        servers[0] = start_server(ports[0], backend_url, models, logs[0])
        wait_ready(ports[0], servers[0])
        restarted_at = time.time()
        _wait_for_acks(out, ACKS_AFTER_RESTART, timeout=30, after=restarted_at)
        stop_file.touch()
        for writer in writers:
            writer.wait(timeout=60)
    finally:
        for writer in writers:
            if writer.poll() is None:
                writer.kill()
                writer.wait(timeout=10)
        for server in servers:
            stop(server)

    acks = _acks(out)
    summaries = [a for a in acks if a["kind"] == "summary"]
    assert len(summaries) == WRITERS, "a writer did not finish"
    assert [s["unexpected"] for s in summaries] == [[]] * WRITERS
    assert all(w.returncode == 0 for w in writers)
    rec_acks = [a for a in acks if a["kind"] == "recommendation"]
    fb_acks = [a for a in acks if a["kind"] == "feedback"]
    # The kill fell in the middle of the run: writes were acknowledged before and after it.
    assert any(a["t"] < killed_at for a in fb_acks)
    assert any(a["t"] > restarted_at for a in fb_acks)

    recs, feedback = _stored(backend_url)
    lost_recs = [a["id"] for a in rec_acks if a["id"] not in recs]
    wrong_recs = [
        a["id"] for a in rec_acks if a["id"] in recs and recs[a["id"]] != a["cutter_life"]
    ]
    lost_fb = [a["id"] for a in fb_acks if a["id"] not in feedback]
    wrong_fb = [
        a["id"]
        for a in fb_acks
        if a["id"] in feedback and feedback[a["id"]] != (a["recommendation_id"], a["comment"])
    ]
    assert lost_recs == [] and wrong_recs == []
    assert lost_fb == [] and wrong_fb == []
    integrity = None
    if backend_url.startswith("sqlite"):
        path = backend_url.removeprefix("sqlite:///")
        with sqlite3.connect(path) as conn:
            integrity = conn.execute("PRAGMA integrity_check").fetchall()
            orphans = conn.execute("PRAGMA foreign_key_check").fetchall()
        assert integrity == [("ok",)]
        assert orphans == []
    backend = "sqlite" if backend_url.startswith("sqlite") else "postgresql"
    figures(
        f"durability_{backend}",
        {
            "backend": backend,
            "server_processes": len(ports),
            "writer_processes": WRITERS,
            "sigkills": 1,
            "acknowledged_recommendations": len(rec_acks),
            "acknowledged_feedback": len(fb_acks),
            "refused_connections_retried": sum(s["transport_errors"] for s in summaries),
            "rows_in_database": {"recommendations": len(recs), "feedback": len(feedback)},
            "rows_lost": len(lost_recs) + len(lost_fb),
            "rows_changed": len(wrong_recs) + len(wrong_fb),
            "integrity_check": integrity[0][0] if integrity else None,
        },
    )
