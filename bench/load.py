"""Loopback load on ``POST /recommend`` + ``POST /feedback`` at 1, 16 and 64 concurrent clients.

    python bench/load.py [--models-dir models] [--model ID] [--stand-in] [--seconds 10]
        [--clients 1,16,64] [--database-dir DIR] [--out bench/results/load.json]

Starts ``uvicorn app.main:app`` on 127.0.0.1 (one worker, a fresh SQLite file, access log at
INFO as in production) and, for each client count, runs that many keep-alive connections for
``--seconds``: each asks for a recommendation and then records feedback on it (decisions in
turn), so both write paths are loaded and every feedback refers to a stored recommendation.
Per endpoint it reports p50/p90/p99 latency and throughput; errors are any answer other than
200/201, a dropped connection or a request that took over 10 s. The server's resident memory
(VmRSS from /proc; psutil is not installed) is read before and after each level, and at the
end the rows in the database are counted against the acknowledgements, and the access log
lines against the requests. The client runs in this process and shares the cores with the
server; its cost is in the numbers. Nothing is asserted: the JSON says whether the targets
(no errors, no memory growth) were met.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sqlite3
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from serving import (  # noqa: E402
    free_port,
    make_stand_in,
    percentiles,
    pick_model,
    post_bytes,
    read_response,
    states,
    stop,
    vm_rss_kib,
    wait_ready,
)

REQUEST_TIMEOUT_S = 10.0
DECISIONS = ("accepted", "rejected", "accepted", "accepted")
# Allocator and cache noise: a level is "no growth" when RSS rose by less than this.
RSS_TOLERANCE_PCT = 5.0


class Level:
    """What the clients of one level saw."""

    def __init__(self) -> None:
        self.latency: dict[str, list[float]] = {"recommend": [], "feedback": []}
        self.statuses: dict[str, dict[str, int]] = {"recommend": {}, "feedback": {}}
        self.errors: dict[str, int] = {}
        self.acked = {"recommend": 0, "feedback": 0}

    def error(self, kind: str) -> None:
        self.errors[kind] = self.errors.get(kind, 0) + 1


async def run_level(
    port: int, clients: int, seconds: float, lives: list[list[float]], level: Level, name: str
) -> float:
    deadline = time.monotonic() + seconds

    async def exchange(reader, writer, endpoint: str, data: bytes) -> tuple[int, bytes] | None:
        start = time.perf_counter()
        writer.write(data)
        try:
            status, body = await asyncio.wait_for(read_response(reader), REQUEST_TIMEOUT_S)
        except TimeoutError:
            level.error(f"{endpoint}: timeout")
            return None
        level.latency[endpoint].append(time.perf_counter() - start)
        counts = level.statuses[endpoint]
        counts[str(status)] = counts.get(str(status), 0) + 1
        return status, body

    async def client(index: int) -> None:
        turn = index
        while time.monotonic() < deadline:
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
            except OSError:
                level.error("connect")
                await asyncio.sleep(0.1)
                continue
            try:
                while time.monotonic() < deadline:
                    turn += 1
                    life = lives[turn % len(lives)]
                    # A machine per client and run (warm-up or level): the strokes of one
                    # tbm_id never go back, and a stroke sent again is a replay, not a row.
                    body = {"cutter_life": life, "tbm_id": f"LOAD-{name}-{index}",
                            "stroke": turn}
                    answer = await exchange(
                        reader, writer, "recommend", post_bytes(port, "/recommend", body)
                    )
                    if answer is None:
                        break
                    status, payload = answer
                    if status != 200:
                        level.error(f"recommend: HTTP {status}")
                        continue
                    level.acked["recommend"] += 1
                    feedback = {
                        "recommendation_id": json.loads(payload)["recommendation_id"],
                        "decision": DECISIONS[turn % len(DECISIONS)],
                        "operator": f"load client {index}",
                    }
                    answer = await exchange(
                        reader, writer, "feedback", post_bytes(port, "/feedback", feedback)
                    )
                    if answer is None:
                        break
                    if answer[0] != 201:
                        level.error(f"feedback: HTTP {answer[0]}")
                        continue
                    level.acked["feedback"] += 1
            except (OSError, asyncio.IncompleteReadError, ValueError):
                level.error("connection dropped")
            finally:
                writer.close()

    start = time.perf_counter()
    await asyncio.gather(*(client(i) for i in range(clients)))
    return time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models-dir", type=Path, default=ROOT / "models")
    parser.add_argument("--model", help="model id (default: models/DEFAULT, else the newest)")
    parser.add_argument("--stand-in", action="store_true",
                        help="serve an untrained cpu-td3-sized checkpoint if none is found")
    parser.add_argument("--seconds", type=float, default=10.0, help="duration of each level")
    parser.add_argument("--warmup-seconds", type=float, default=2.0)
    parser.add_argument("--clients", default="1,16,64", help="comma-separated client counts")
    parser.add_argument("--database-dir", type=Path, help="folder of the SQLite file")
    parser.add_argument("--log-level", default="INFO", choices=["INFO", "WARNING"],
                        help="WARNING drops the access lines, to see what they cost")
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/load.json")
    args = parser.parse_args()
    if not 0 < args.seconds <= 120 or not 0 <= args.warmup_seconds <= 30:
        parser.error("--seconds must be in (0, 120] and --warmup-seconds in [0, 30]")
    levels = [int(c) for c in args.clients.split(",")]
    if not levels or any(c < 1 or c > 256 for c in levels):
        parser.error("--clients: counts between 1 and 256")

    load_before = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="load-bench-"))
    checkpoint = pick_model(args.models_dir, args.model)
    models_dir, stand_in = args.models_dir, False
    if checkpoint is None:
        if not args.stand_in:
            print(f"error: no loadable model in {args.models_dir} (--stand-in)", file=sys.stderr)
            return 2
        models_dir = work / "models"
        checkpoint = make_stand_in(models_dir)
        stand_in = True
    lives = states(checkpoint.n_cutters, 512, seed=3_000_000)
    database = (args.database_dir or work) / f"load-{os.getpid()}.sqlite"
    log_path = work / "server.log"
    port = free_port()
    env = {
        **os.environ,
        "TBM_MODELS_DIR": str(models_dir),
        "TBM_DATABASE_URL": f"sqlite:///{database}",
        "TBM_ACTIVE_MODEL": checkpoint.model_id,
        "TBM_LOG_LEVEL": args.log_level,
    }
    env.pop("TBM_API_KEY", None)
    with log_path.open("wb") as log:
        server = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
             "--port", str(port), "--workers", "1", "--no-access-log"],
            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
        )
    results = []
    totals = {"recommend": 0, "feedback": 0, "requests": 0}
    try:
        wait_ready(port, server, timeout=120.0)
        rss_ready = vm_rss_kib(server.pid)
        for clients in levels:
            warm = Level()
            asyncio.run(
                run_level(port, clients, args.warmup_seconds, lives, warm, f"warm{clients}")
            )
            level = Level()
            rss_start = vm_rss_kib(server.pid)
            wall = asyncio.run(run_level(port, clients, args.seconds, lives, level, f"{clients}"))
            rss_end = vm_rss_kib(server.pid)
            for seen in (warm, level):
                for endpoint in ("recommend", "feedback"):
                    totals[endpoint] += seen.acked[endpoint]
                    totals["requests"] += len(seen.latency[endpoint])
                    totals["requests"] += sum(
                        v for k, v in seen.errors.items() if k == f"{endpoint}: timeout"
                    )
            growth = None
            if rss_start and rss_end:
                growth = 100.0 * (rss_end - rss_start) / rss_start
            answered = sum(len(v) for v in level.latency.values())
            results.append({
                "clients": clients,
                "seconds": wall,
                "requests": answered,
                "requests_per_s": answered / wall,
                "plans_with_feedback_per_s": level.acked["feedback"] / wall,
                "recommend": {**percentiles(level.latency["recommend"]),
                              "per_s": len(level.latency["recommend"]) / wall,
                              "statuses": level.statuses["recommend"]},
                "feedback": {**percentiles(level.latency["feedback"]),
                             "per_s": len(level.latency["feedback"]) / wall,
                             "statuses": level.statuses["feedback"]},
                "errors": sum(level.errors.values()),
                "errors_by_kind": level.errors,
                "warmup_errors": sum(warm.errors.values()),
                "server_rss_kib": {"start": rss_start, "end": rss_end,
                                   "growth_pct": growth},
            })
        rss_final = vm_rss_kib(server.pid)
    finally:
        stop(server, grace=30.0)
    with sqlite3.connect(database) as conn:
        rows = {
            table: conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]
            for table in ("recommendations", "feedback")
        }
    access = [line for line in log_path.read_text().splitlines() if '"app.access"' in line]
    load_lines = sum('"/recommend"' in line or '"/feedback"' in line for line in access)
    for suffix in ("", "-wal", "-shm"):
        Path(f"{database}{suffix}").unlink(missing_ok=True)

    errors = sum(r["errors"] + r["warmup_errors"] for r in results)
    result = {
        "benchmark": "POST /recommend then POST /feedback per client, uvicorn 1 worker, loopback",
        "command": "python bench/load.py " + " ".join(sys.argv[1:]),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            # The cores are shared with other people's jobs; this says how busy they were.
            "load_average_1min_before": load_before,
            "load_average_1min_after": os.getloadavg()[0],
        },
        "model": {"id": checkpoint.model_id, "algorithm": checkpoint.algorithm,
                  "net_arch": checkpoint.manifest.net_arch, "n_cutters": checkpoint.n_cutters,
                  "untrained_stand_in": stand_in},
        "database": "SQLite WAL, synchronous=FULL (durable on commit)",
        "log_level": args.log_level,
        "seconds_per_level": args.seconds,
        "warmup_seconds_per_level": args.warmup_seconds,
        "levels": results,
        "server_rss_kib": {"ready": rss_ready, "end": rss_final},
        "stored": {
            "acknowledged": {"recommendations": totals["recommend"],
                             "feedback": totals["feedback"]},
            "rows": rows,
            "all_stored": rows == {"recommendations": totals["recommend"],
                                   "feedback": totals["feedback"]},
        },
        "access_log": {"requests_sent": totals["requests"], "lines": load_lines,
                       "one_line_per_request": load_lines == totals["requests"]
                       if args.log_level == "INFO" else None},
        "targets": {
            "zero_errors": errors == 0,
            "rss_growth_below_pct": RSS_TOLERANCE_PCT,
            "no_rss_growth": all(
                r["server_rss_kib"]["growth_pct"] is not None
                and r["server_rss_kib"]["growth_pct"] < RSS_TOLERANCE_PCT
                for r in results
            ),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    for r in results:
        print(
            f"{r['clients']:>3} clients: {r['requests_per_s']:.0f} req/s; recommend p50 "
            f"{r['recommend'].get('p50_ms', float('nan')):.2f} ms p99 "
            f"{r['recommend'].get('p99_ms', float('nan')):.2f} ms; feedback p50 "
            f"{r['feedback'].get('p50_ms', float('nan')):.2f} ms p99 "
            f"{r['feedback'].get('p99_ms', float('nan')):.2f} ms; errors {r['errors']}; "
            f"RSS {r['server_rss_kib']['start']} -> {r['server_rss_kib']['end']} KiB"
        )
    print(f"stored {rows} of {result['stored']['acknowledged']}; access lines {load_lines} for "
          f"{totals['requests']} requests; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
