"""The first burst of concurrent clients after the service starts: every status, and how long
the slowest requests waited.

    python bench/first_burst.py [--models-dir models] [--model ID] [--starts 10] [--first 200]
        [--burst 200] [--clients 16] [--database-dir DIR] [--out bench/results/first_burst.json]

Why: a version of the writer that committed a lone request's row on the event loop's thread
(``3d6dcb4``, withdrawn; docs/service.md, "Speed") stalled the first requests of the connections
that opened last in the first 16-client burst after start-up for 250-360 ms, so that later
strokes of their machines were stored first and theirs refused as stale (409). Any new version
of the store's hand-off has to pass this. Each of ``--starts`` times the bench starts ``uvicorn
app.main:app`` (one worker, loopback) on a fresh SQLite file, sends ``--first`` keyed
recommendations from one connection, then ``--burst`` from ``--clients`` connections opened at
once (each machine's strokes rising in the order they are sent, as in
``bench/recommend_latency.py``: none is stale unless the service stores them out of order), and
records each answer's status and the slowest requests: their connection and wait. It checks
that the service started and counts the answers that were not 200; nothing is asserted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from serving import (  # noqa: E402
    percentiles,
    pick_model,
    post_bytes,
    read_response,
    start_service,
    states,
    stop,
)

SLOWEST = 5


async def send(port: int, bodies: list[bytes], clients: int) -> list[dict]:
    """Every request's status, wait and connection; the connections open at once and take the
    next request (from the end of the list) as each answer arrives."""
    queue = list(range(len(bodies)))
    answers: list[dict] = []

    async def client(connection: int) -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            first = True
            while queue:
                i = queue.pop()
                start = time.perf_counter()
                writer.write(bodies[i])
                status, _ = await read_response(reader)
                answers.append(
                    {
                        "request": i,
                        "connection": connection,
                        "first_of_connection": first,
                        "status": status,
                        "ms": (time.perf_counter() - start) * 1000.0,
                    }
                )
                first = False
        finally:
            writer.close()

    await asyncio.gather(*(client(c) for c in range(clients)))
    return answers


def stream(lives: list[list[float]], tag: str, count: int) -> list[dict]:
    # 64 machines; popped from the end, so each machine's strokes rise in the order sent.
    return [
        {"cutter_life": lives[i % len(lives)], "tbm_id": f"TBM-{tag}-{i % 64}", "stroke": count - i}
        for i in range(count)
    ]


def statuses(answers: list[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for answer in answers:
        counts[str(answer["status"])] = counts.get(str(answer["status"]), 0) + 1
    return dict(sorted(counts.items()))


def one_start(args: argparse.Namespace, model_id: str, n_cutters: int, index: int) -> dict:
    folder = Path(tempfile.mkdtemp(prefix="first-burst-", dir=args.database_dir))
    port, server = start_service(args.models_dir, folder / "first-burst.sqlite", model_id)
    try:
        lives = states(n_cutters, 512, seed=3_000_000 + index)
        alone = [post_bytes(port, "/recommend", b) for b in stream(lives, f"{index}-a", args.first)]
        burst = [post_bytes(port, "/recommend", b) for b in stream(lives, f"{index}-b", args.burst)]
        first = asyncio.run(send(port, alone, 1))
        crowd = asyncio.run(send(port, burst, args.clients))
    finally:
        stop(server)
    slowest = sorted(crowd, key=lambda a: a["ms"], reverse=True)[:SLOWEST]
    return {
        "start": index,
        "one_client": {"statuses": statuses(first), **percentiles([a["ms"] / 1000 for a in first])},
        "burst": {
            "statuses": statuses(crowd),
            **percentiles([a["ms"] / 1000 for a in crowd]),
            "first_of_each_connection_ms": sorted(
                round(a["ms"], 2) for a in crowd if a["first_of_connection"]
            ),
            "slowest": [{**a, "ms": round(a["ms"], 2)} for a in slowest],
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models-dir", type=Path, default=ROOT / "models")
    parser.add_argument("--model", help="model id (default: models/DEFAULT, else the newest)")
    parser.add_argument("--starts", type=int, default=10, help="fresh starts of the service")
    parser.add_argument("--first", type=int, default=200, help="requests from one client first")
    parser.add_argument("--burst", type=int, default=200, help="requests of the burst")
    parser.add_argument("--clients", type=int, default=16, help="connections of the burst")
    parser.add_argument(
        "--database-dir", type=Path, default=None,
        help="folder of the SQLite files (default: a temporary folder on the disk)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/first_burst.json")
    args = parser.parse_args(argv)
    for name in ("starts", "first", "burst", "clients"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: at least 1")
    checkpoint = pick_model(args.models_dir, args.model)
    if checkpoint is None:
        print(f"error: no loadable model in {args.models_dir}", file=sys.stderr)
        return 2
    runs = [
        one_start(args, checkpoint.model_id, checkpoint.n_cutters, index)
        for index in range(args.starts)
    ]
    refused = sum(
        count
        for run in runs
        for part in ("one_client", "burst")
        for status, count in run[part]["statuses"].items()
        if status != "200"
    )
    report = {
        "benchmark": "the first burst of concurrent clients after each fresh start of the service",
        "command": shlex.join(
            ["python", "bench/first_burst.py", *(sys.argv[1:] if argv is None else argv)]
        ),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "load_average_1min_after": os.getloadavg()[0],
        "model": {"id": checkpoint.model_id, "n_cutters": checkpoint.n_cutters},
        "starts": args.starts,
        "first": args.first,
        "burst": args.burst,
        "clients": args.clients,
        "answers_not_200": refused,
        "slowest_burst_ms": max(run["burst"]["max_ms"] for run in runs),
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    for run in runs:
        b = run["burst"]
        print(
            f"start {run['start']}: one client {run['one_client']['statuses']}, burst "
            f"{b['statuses']}, p50 {b['p50_ms']:.1f} ms, slowest {b['max_ms']:.1f} ms "
            f"(connection {b['slowest'][0]['connection']})"
        )
    print(f"answers not 200: {refused}; slowest in a burst {report['slowest_burst_ms']:.1f} ms")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
