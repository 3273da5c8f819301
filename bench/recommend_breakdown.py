"""Where the CPU of ``POST /recommend`` goes: the service next to variants of itself with one
part taken out, side by side in one process, rounds interleaved.

``bench/recommend_latency.py`` measures the service through a real uvicorn; on these shared
cores its figures move by a factor of two between rounds with the load of other jobs, which
hides what a change saves. Here the apps are called through ASGI directly (no sockets, no HTTP
parsing, the same request bodies as that bench), all variants in one process and each round of
each variant right after the same round of the others, so a slow moment of the machine falls
on all of them alike. Each variant's figure is the median over rounds of the CPU time per
request (all threads: the writer thread's insert included) and of the wall time per request.

Variants (each a full app with its own fresh SQLite file, built by ``app.main.create_app``):

- ``service``: as served.
- ``no-middleware``: without the service's own middleware (request log, body limit,
  Prometheus metrics); FastAPI's and Starlette's own stay.
- ``advice-cached``: the advisor answers each state from a cache filled in the warm-up round:
  the request without the model, the rule and the scoring.
- ``store-inline``: the recommendation is inserted and committed on the event loop's thread,
  not handed to the writer thread: what the hand-off itself costs.
- ``store-skipped``: nothing is stored (the writer answers at once): what storing costs.
- ``bare``: all of the above taken out at once.

The difference between ``service`` and a variant estimates what the part taken out costs in the
service, where the caches are shared with everything else a request does (an advisor called in
a loop of its own is two to three times cheaper than inside a request).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import Future
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from serving import pick_model, states  # noqa: E402

VARIANTS = ("service", "no-middleware", "advice-cached", "store-inline", "store-skipped", "bare")
SERVICE_MIDDLEWARE = ("RequestLog", "BodySizeLimit", "CachedHandlerMetrics")


class _SkippedStore:
    """A writer that stores nothing and answers at once (``store-skipped``, ``bare``)."""

    def __init__(self, writer: Any) -> None:
        self._writer = writer

    def submit(self, row: dict[str, Any]) -> Future[None]:
        done: Future[None] = Future()
        done.set_result(None)
        return done

    async def committed(self, done: Future[None]) -> None:
        done.result()

    def close(self) -> None:
        self._writer.close()


class _InlineStore(_SkippedStore):
    """The service's writer, but each row committed on the calling (event loop) thread."""

    def submit(self, row: dict[str, Any]) -> Future[None]:
        done: Future[None] = Future()
        # The writer's own batch commit (its error handling and all), called directly.
        self._writer._commit([(row, done)])
        return done


def _cached_advice(advise: Callable[..., Any]) -> Callable[..., Any]:
    answers: dict[bytes, Any] = {}

    def cached(checkpoint: Any, life: np.ndarray, blocky_broken: Any, previous: Any) -> Any:
        key = life.tobytes()
        known = answers.get(key)
        if known is None:
            known = answers[key] = advise(checkpoint, life, blocky_broken, previous)
        return known

    return cached


async def _start(app: Any) -> tuple[asyncio.Queue, asyncio.Task]:
    messages: asyncio.Queue = asyncio.Queue()
    await messages.put({"type": "lifespan.startup"})
    started = asyncio.Event()
    failure: list[str] = []

    async def receive() -> dict:
        return await messages.get()

    async def send(message: dict) -> None:
        if message["type"] == "lifespan.startup.failed":
            failure.append(message.get("message", ""))
        started.set()

    task = asyncio.create_task(
        app({"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}}, receive, send)
    )
    await started.wait()
    if failure:
        raise RuntimeError(f"the app did not start: {failure[0]}")
    return messages, task


def _scope(body: bytes) -> dict[str, Any]:
    return {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/recommend",
        "raw_path": b"/recommend",
        "query_string": b"",
        "root_path": "",
        "headers": [
            (b"host", b"127.0.0.1"),
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
        ],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
        "state": {},
    }


async def _post(app: Any, body: bytes) -> int:
    delivered = False
    status = 0

    async def receive() -> dict:
        nonlocal delivered
        if delivered:  # the client stays connected until the answer is sent
            await asyncio.Event().wait()
        delivered = True
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(message: dict) -> None:
        nonlocal status
        if message["type"] == "http.response.start":
            status = message["status"]

    await app(_scope(body), receive, send)
    return status


def _variant_app(name: str, database_dir: Path, models_dir: Path, model_id: str) -> Any:
    from app.core.config import Settings
    from app.main import create_app

    database = Path(tempfile.mkdtemp(dir=database_dir)) / "breakdown.sqlite"
    app = create_app(
        Settings(
            database_url=f"sqlite:///{database}",
            models_dir=models_dir,
            active_model=model_id,
            log_level="WARNING",
            # Open, as bench/recommend_latency.py serves it: a key check is not measured here.
            api_key=None,
            recommend_key=None,
        )
    )
    if name in ("no-middleware", "bare"):
        # Before the first call, which builds the middleware stack from this list.
        app.user_middleware = [
            m for m in app.user_middleware if m.cls.__name__ not in SERVICE_MIDDLEWARE
        ]
    return app


def _patch_started(name: str, app: Any) -> None:
    state = app.state
    if name in ("advice-cached", "bare"):
        state.advisor.advise = _cached_advice(state.advisor.advise)
    if name in ("store-skipped", "bare"):
        state.writer = _SkippedStore(state.writer)
    elif name == "store-inline":
        state.writer = _InlineStore(state.writer)


def _bodies(lives: list[list[float]], tag: str, count: int) -> list[bytes]:
    # Each machine's strokes rise in the order sent (the stroke ledger refuses a stale one).
    return [
        json.dumps(
            {"cutter_life": lives[i % len(lives)], "tbm_id": f"TBM-{tag}-{i % 64}", "stroke": i + 1}
        ).encode()
        for i in range(count)
    ]


async def measure(
    variants: list[str], lives: list[list[float]], requests: int, rounds: int,
    database_dir: Path, models_dir: Path, model_id: str,
) -> dict[str, list[dict[str, float]]]:
    apps: dict[str, tuple[Any, asyncio.Queue, asyncio.Task]] = {}
    try:
        for name in variants:
            app = _variant_app(name, database_dir, models_dir, model_id)
            messages, task = await _start(app)
            apps[name] = (app, messages, task)
            _patch_started(name, app)
        per_round: dict[str, list[dict[str, float]]] = {name: [] for name in variants}
        # Round 0 warms every variant up (and fills the advice cache); it is not kept.
        for round_index in range(rounds + 1):
            for name in variants:
                app = apps[name][0]
                bodies = _bodies(lives, f"{round_index}", requests)
                wall, cpu = time.perf_counter(), time.process_time()
                statuses = [await _post(app, body) for body in bodies]
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
                refused = [s for s in statuses if s != 200]
                if refused:
                    raise RuntimeError(
                        f"{name}: {len(refused)} answers were not 200: {refused[:5]}"
                    )
                if round_index:
                    per_round[name].append(
                        {"wall_ms": wall * 1000 / requests, "cpu_ms": cpu * 1000 / requests}
                    )
        return per_round
    finally:
        for _, messages, task in apps.values():
            await messages.put({"type": "lifespan.shutdown"})
            await task


def summarise(per_round: dict[str, list[dict[str, float]]]) -> dict[str, Any]:
    medians = {
        name: {
            figure: float(statistics.median(r[figure] for r in rounds))
            for figure in ("wall_ms", "cpu_ms")
        }
        for name, rounds in per_round.items()
    }
    variants = {
        name: {**medians[name], "per_round": per_round[name]} for name in per_round
    }
    service = medians.get("service")
    parts = {}
    if service is not None:
        for name, figures in medians.items():
            if name != "service":
                parts[name] = {
                    "cpu_ms_saved": service["cpu_ms"] - figures["cpu_ms"],
                    "share_of_service_cpu": (service["cpu_ms"] - figures["cpu_ms"])
                    / service["cpu_ms"],
                }
    return {"variants": variants, "service_minus_variant": parts}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models-dir", type=Path, default=ROOT / "models")
    parser.add_argument("--model", help="model id (default: models/DEFAULT, else the newest)")
    parser.add_argument("--requests", type=int, default=1000, help="requests per variant and round")
    parser.add_argument("--rounds", type=int, default=5, help="rounds kept (after one warm-up)")
    parser.add_argument(
        "--variants", default=",".join(VARIANTS),
        help=f"comma-separated, from {', '.join(VARIANTS)}",
    )
    parser.add_argument(
        "--no-entry", action="store_true",
        help="states with no cutter at 0 (most strokes of a drive); default: the latency "
        "bench's states, a cutter at 0 in 88%% of them",
    )
    parser.add_argument(
        "--database-dir", type=Path, default=Path("/dev/shm") if Path("/dev/shm").is_dir()
        else None, help="folder of the SQLite files (default /dev/shm: no disk fsync)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/recommend_breakdown.json")
    args = parser.parse_args(argv)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or not variants:
        parser.error(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
    if args.requests < 1 or args.rounds < 1:
        parser.error("--requests and --rounds must be at least 1")
    checkpoint = pick_model(args.models_dir, args.model)
    if checkpoint is None:
        print(f"error: no loadable model in {args.models_dir}", file=sys.stderr)
        return 2
    lives = states(checkpoint.n_cutters, 512, seed=2_000_000)
    if args.no_entry:
        lives = [[max(v, 0.01) for v in life] for life in lives]
    database_dir = args.database_dir or Path(tempfile.gettempdir())
    load_before = os.getloadavg()[0]
    import uvloop

    per_round = uvloop.run(
        measure(variants, lives, args.requests, args.rounds, database_dir, args.models_dir,
                checkpoint.model_id)
    )
    command = shlex.join(
        ["python", "bench/recommend_breakdown.py", *(sys.argv[1:] if argv is None else argv)]
    )
    report = {
        "benchmark": "POST /recommend in process (ASGI, no sockets): the service next to "
        "variants with one part taken out, rounds interleaved",
        "command": command,
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": {"id": checkpoint.model_id, "n_cutters": checkpoint.n_cutters},
        "states": "no cutter at 0" if args.no_entry else "bench/serving.states (88% entries)",
        "requests_per_round": args.requests,
        "rounds": args.rounds,
        "database_dir": str(database_dir),
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0]},
        **summarise(per_round),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for name, figures in report["variants"].items():
        saved = report["service_minus_variant"].get(name)
        extra = "" if saved is None else f"  (service - this: {saved['cpu_ms_saved']:+.3f} ms)"
        print(f"{name:14s} cpu {figures['cpu_ms']:.3f} ms  wall {figures['wall_ms']:.3f} ms{extra}")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
