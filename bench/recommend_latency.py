"""Latency and throughput of ``POST /recommend`` through a real uvicorn, next to a bare FastAPI
endpoint and the bare policy.

    python bench/recommend_latency.py [--models-dir models] [--model ID] [--stand-in]
        [--requests 2000] [--rounds 5] [--sqlite-synchronous FULL|NORMAL] [--database-dir DIR]
        [--out bench/results/recommend_latency.json]

Starts ``uvicorn app.main:app`` on loopback with one worker and a fresh SQLite database (WAL,
synchronous=FULL by default: every recommendation is committed durably before the answer;
``--sqlite-synchronous NORMAL`` measures the weaker setting, no fsync per commit), then sends
``--requests`` recommendations from 1 and from 16 concurrent keep-alive connections, taking turns
``--rounds`` times; each figure is reported per round and as the median round. Beside it, in
the same rounds and through the same uvicorn settings and client, a bare FastAPI endpoint
(``bench/bare_app.py``: the same request body validated, a fixed answer, no model, no database,
no middleware) gets the same requests; the JSON reports both and their ratio. The client
is a lean asyncio HTTP/1.1 loop in this process (it shares the 2 cores with the server; its own
cost is in the numbers). In the same run it times the bare forward pass of the policy
(``Checkpoint.predict`` under ``torch.inference_mode``), the service's numpy path to the plan
(``Checkpoint.predict_plan``), the whole advisor without HTTP or the
database, Stable-Baselines3's ``predict``, an fsync and a bare SQLite commit on the database's
disk. It checks that every request was stored, and counts the warm-up requests' statuses (a
refused one would otherwise show only as a row missing).

``--stand-in`` serves an untrained checkpoint with the ``cpu-td3`` preset's network (latency
does not depend on the weights) when no trained model is in ``--models-dir``; the JSON says so.
Targets (issues 4 and 16): p50 under 2 ms at 1 client and over 500 requests/s at 16, with the
default model. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from serving import (  # noqa: E402
    cpu_seconds,
    free_port,
    make_stand_in,
    percentiles,
    pick_model,
    post_bytes,
    read_response,
    states,
    wait_ready,
)

from app.services.advisor import Advisor  # noqa: E402
from tbmsim.checkpoint import Checkpoint  # noqa: E402

TARGET_P50_MS = 2.0
TARGET_RPS = 500.0


def time_calls(call, inputs: list, rounds: int) -> list[float]:
    samples = []
    for i in range(rounds):
        item = inputs[i % len(inputs)]
        start = time.perf_counter()
        call(item)
        samples.append(time.perf_counter() - start)
    return samples


def bare_forward(checkpoint: Checkpoint, lives: list[list[float]], rounds: int) -> dict:
    n = checkpoint.n_cutters
    observations = [checkpoint.observe(np.asarray(life)) for life in lives]
    time_calls(checkpoint.predict, observations, 200)  # warm-up
    out = percentiles(time_calls(checkpoint.predict, observations, rounds))
    # The service's own path to the plan: the numpy actor, torch at a close call.
    time_calls(checkpoint.predict_plan, observations, 200)
    plan_path = percentiles(time_calls(checkpoint.predict_plan, observations, rounds))
    advisor = Advisor()
    arrays = [np.asarray(life) for life in lives]
    time_calls(lambda life: advisor.advise(checkpoint, life, [], None), arrays, 100)
    advise = percentiles(
        time_calls(lambda life: advisor.advise(checkpoint, life, [], None), arrays, rounds // 2)
    )
    result = {
        "checkpoint_predict": out,
        "checkpoint_predict_plan": plan_path,
        "advisor_without_http_or_db": advise,
    }
    try:
        from tbmsim.env import CutterChangingEnv
        from trainer.agents import rebuild_sb3_model

        sb3 = rebuild_sb3_model(checkpoint, CutterChangingEnv(checkpoint.site_config))
        obs32 = [np.asarray(o, dtype=np.float32) for o in observations]

        def sb3_predict(o):
            return sb3.predict(o, deterministic=True)

        time_calls(sb3_predict, obs32, 100)
        result["sb3_predict"] = percentiles(time_calls(sb3_predict, obs32, rounds // 2))
        from tbmsim.actions import decode

        pairs = [(sb3.predict(o, deterministic=True)[0], checkpoint.predict(o)) for o in obs32]
        # SB3 rescales tanh's output to the action box, which moves the last float32 bit.
        result["plain_torch_vs_sb3"] = {
            "states": len(pairs),
            "max_abs_difference": float(max(np.abs(a - b).max() for a, b in pairs)),
            "same_decoded_plans": sum(decode(a, n) == decode(b, n) for a, b in pairs),
        }
    except Exception as err:  # noqa: BLE001 - the comparison is extra information
        result["sb3_predict"] = f"not measured: {type(err).__name__}: {err}"
    return result


def fsync_cost_ms(folder: Path, rounds: int = 50) -> float:
    """Median time of a small write + fsync in the database's folder: the floor of a commit."""
    path = folder / f".fsync-probe-{os.getpid()}"
    samples = []
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        for _ in range(rounds):
            start = time.perf_counter()
            os.write(fd, b"x" * 512)
            os.fsync(fd)
            samples.append(time.perf_counter() - start)
    finally:
        os.close(fd)
        path.unlink(missing_ok=True)
    return float(np.median(samples) * 1000)


def sqlite_commit_ms(folder: Path, synchronous: str, rounds: int = 200) -> float:
    """Median time of a bare SQLite commit of one row about the size of a recommendation, in WAL
    mode with ``synchronous``, in the database's folder: the floor of a stored answer. With FULL
    SQLite syncs the WAL with fdatasync, which can cost much less than the fsync above (that one
    also writes the file's metadata)."""
    path = folder / f".commit-probe-{os.getpid()}.sqlite"
    samples = []
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute(f"PRAGMA synchronous={synchronous}")
        conn.execute("CREATE TABLE t (id INTEGER PRIMARY KEY, v TEXT)")
        for _ in range(rounds):
            start = time.perf_counter()
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("INSERT INTO t (v) VALUES (?)", ("x" * 2000,))
            conn.execute("COMMIT")
            samples.append(time.perf_counter() - start)
    finally:
        conn.close()
        for suffix in ("", "-wal", "-shm"):
            Path(f"{path}{suffix}").unlink(missing_ok=True)
    return float(np.median(samples) * 1000)


def healthz_bytes(port: int) -> bytes:
    return f"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode()


async def run_clients(port: int, bodies: list[bytes], clients: int) -> dict:
    queue = list(range(len(bodies)))
    latencies: list[float] = []
    statuses: dict[int, int] = {}

    async def client() -> None:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            while queue:
                i = queue.pop()
                start = time.perf_counter()
                writer.write(bodies[i])
                status, _ = await read_response(reader)
                latencies.append(time.perf_counter() - start)
                statuses[status] = statuses.get(status, 0) + 1
        finally:
            writer.close()

    start = time.perf_counter()
    await asyncio.gather(*(client() for _ in range(clients)))
    wall = time.perf_counter() - start
    return {
        "clients": clients,
        "requests": len(latencies),
        "statuses": {str(k): v for k, v in sorted(statuses.items())},
        "requests_per_s": len(latencies) / wall,
        "wall_s": wall,
        **percentiles(latencies),
    }


def median_round(runs: list[dict]) -> dict:
    """One client count over its rounds: the median of each figure, and every round's."""
    figures = ("p50_ms", "p90_ms", "p99_ms", "requests_per_s", "server_cpu_ms_per_request")
    statuses: dict[str, int] = {}
    for run in runs:
        for status, count in run["statuses"].items():
            statuses[status] = statuses.get(status, 0) + count
    return {
        "clients": runs[0]["clients"],
        "rounds": len(runs),
        "requests": sum(r["requests"] for r in runs),
        "statuses": statuses,
        **{name: float(statistics.median(r[name] for r in runs)) for name in figures},
        "per_round": [{name: r[name] for name in figures} for r in runs],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models-dir", type=Path, default=ROOT / "models")
    parser.add_argument("--model", help="model id (default: models/DEFAULT, else the newest)")
    parser.add_argument("--stand-in", action="store_true",
                        help="serve an untrained cpu-td3-sized checkpoint if none is found")
    parser.add_argument("--requests", type=int, default=2000, help="requests per scenario")
    parser.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="1 and 16 clients take turns this many times on one server; the JSON keeps every "
        "round and judges the targets on the median round (the cores are shared: one round can "
        "fall on a slow moment)",
    )
    parser.add_argument(
        "--database-dir",
        type=Path,
        help="folder of the SQLite file (default: a temporary folder on the disk); e.g. /dev/shm "
        "to see what the disk's fsync costs",
    )
    parser.add_argument(
        "--sqlite-synchronous",
        choices=("FULL", "NORMAL"),
        default="FULL",
        help="TBM_SQLITE_SYNCHRONOUS of the server (default FULL, the service's default)",
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench/results/recommend_latency.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    load_before = os.getloadavg()[0]
    work = Path(tempfile.mkdtemp(prefix="recommend-bench-"))
    checkpoint = pick_model(args.models_dir, args.model)
    models_dir = args.models_dir
    stand_in = False
    if checkpoint is None:
        if not args.stand_in:
            print(f"error: no loadable model in {args.models_dir} (--stand-in)", file=sys.stderr)
            return 2
        models_dir = work / "models"
        checkpoint = make_stand_in(models_dir)
        stand_in = True
    n = checkpoint.n_cutters
    lives = states(n, 512, seed=2_000_000)
    bare = bare_forward(checkpoint, lives, rounds=4000)

    database = (args.database_dir or work) / f"bench-{os.getpid()}.sqlite"
    port = free_port()
    env = {
        **os.environ,
        "TBM_MODELS_DIR": str(models_dir),
        "TBM_DATABASE_URL": f"sqlite:///{database}",
        "TBM_ACTIVE_MODEL": checkpoint.model_id,
        "TBM_LOG_LEVEL": "WARNING",
        "TBM_SQLITE_SYNCHRONOUS": args.sqlite_synchronous,
    }
    env.pop("TBM_API_KEY", None)
    uvicorn = ["--host", "127.0.0.1", "--workers", "1", "--log-level", "warning",
               "--no-access-log"]
    server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--port", str(port), *uvicorn],
        cwd=ROOT,
        env=env,
    )
    bare_port = free_port()
    bare_server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "bare_app:app", "--port", str(bare_port), *uvicorn],
        cwd=ROOT / "bench",
        env=env,
    )
    try:
        wait_ready(port, server, timeout=120.0)
        wait_ready(bare_port, bare_server, timeout=120.0)
        # The floor: an endpoint that does nothing, through the same server and client.
        probe = [healthz_bytes(port)] * min(args.requests, 1000)
        asyncio.run(run_clients(port, probe[:100], 1))
        floor = asyncio.run(run_clients(port, probe, 1))
        rounds: dict[int, list[dict]] = {1: [], 16: []}
        bare_rounds: dict[int, list[dict]] = {1: [], 16: []}
        warm_statuses: dict[str, int] = {}
        sent = 0

        def stream(tag: str, count: int) -> list[dict]:
            # Every (tbm_id, stroke) is new (a repeated key is a replay, not a stored row: the
            # stroke ledger), and each machine's strokes rise in the order run_clients pops
            # them (from the end). 64 machines, so that one machine's next stroke leaves 63
            # requests after the one before it: none arrives stale at 16 clients.
            return [
                {
                    "cutter_life": lives[i % len(lives)],
                    "tbm_id": f"TBM-{tag}-{i % 64}",
                    "stroke": count - i,
                }
                for i in range(count)
            ]

        for round_index in range(args.rounds):
            for clients in rounds:
                warm_up = stream(f"{round_index}-{clients}-warm", 200)
                requests = stream(f"{round_index}-{clients}", args.requests)
                # The service, then the bare endpoint, each warmed up first.
                for target, process, into in (
                    (port, server, rounds),
                    (bare_port, bare_server, bare_rounds),
                ):
                    bodies = [post_bytes(target, "/recommend", body) for body in requests]
                    warm = [post_bytes(target, "/recommend", body) for body in warm_up]
                    warmed = asyncio.run(run_clients(target, warm, clients))
                    if target == port:
                        # Counted too: a refused warm-up request (a 409 for a stroke stored
                        # out of order) would otherwise show only as a row missing.
                        for status, count in warmed["statuses"].items():
                            warm_statuses[status] = warm_statuses.get(status, 0) + count
                    cpu_before = cpu_seconds(process.pid)
                    scenario = asyncio.run(run_clients(target, bodies, clients))
                    # CPU the server spent per request: what the load on the shared cores
                    # cannot hide.
                    scenario["server_cpu_ms_per_request"] = (
                        (cpu_seconds(process.pid) - cpu_before) * 1000 / scenario["requests"]
                    )
                    into[clients].append(scenario)
                sent += 200 + args.requests
        scenarios = [median_round(runs) for runs in rounds.values()]
        bare_scenarios = [median_round(runs) for runs in bare_rounds.values()]
    finally:
        for process in (server, bare_server):
            process.terminate()
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
    with sqlite3.connect(database) as conn:
        stored = conn.execute("SELECT COUNT(*) FROM recommendations").fetchone()[0]
    fsync_ms = fsync_cost_ms(database.parent)
    commit_ms = {mode: sqlite_commit_ms(database.parent, mode) for mode in ("FULL", "NORMAL")}
    for suffix in ("", "-wal", "-shm"):
        Path(f"{database}{suffix}").unlink(missing_ok=True)

    result = {
        "benchmark": "POST /recommend through uvicorn (1 worker, loopback), recommendation stored",
        "command": "python bench/recommend_latency.py " + " ".join(sys.argv[1:]),
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpu_count": os.cpu_count(),
            "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(),
            # The cores are shared with other people's jobs; this says how busy they were.
            "load_average_1min_before": load_before,
            "load_average_1min_after": os.getloadavg()[0],
        },
        "model": {
            "id": checkpoint.model_id,
            "algorithm": checkpoint.algorithm,
            "net_arch": checkpoint.manifest.net_arch,
            "n_cutters": n,
            "untrained_stand_in": stand_in,
        },
        "database": {
            "engine": f"SQLite WAL, synchronous={args.sqlite_synchronous}"
            + (
                " (durable on commit)"
                if args.sqlite_synchronous == "FULL"
                else " (no fsync per commit: survives a process crash, not a power cut)"
            ),
            "file": str(database),
            "fsync_ms_p50": fsync_ms,
            "sqlite_commit_ms_p50": commit_ms,
        },
        "bare_policy": bare,
        "http": scenarios,
        "bare_fastapi": {
            "endpoint": "POST /recommend of bench/bare_app.py: RecommendRequest validated, a "
            "fixed answer; no model, database or middleware; same uvicorn settings and client",
            "http": bare_scenarios,
        },
        "ratio_service_to_bare": {
            f"{s['clients']}_clients": {
                "p50": s["p50_ms"] / b["p50_ms"],
                "requests_per_s": s["requests_per_s"] / b["requests_per_s"],
                "server_cpu_ms_per_request": s["server_cpu_ms_per_request"]
                / b["server_cpu_ms_per_request"],
            }
            for s, b in zip(scenarios, bare_scenarios, strict=True)
        },
        "http_floor_get_healthz_1_client": floor,
        "stored": {
            "sent": sent,
            "rows": stored,
            "all_stored": stored == sent,
            "warm_up_statuses": dict(sorted(warm_statuses.items())),
        },
        "targets": {
            "p50_ms_below": TARGET_P50_MS,
            "requests_per_s_above": TARGET_RPS,
            "met": {
                f"{s['clients']}_clients": {
                    "p50": s["p50_ms"] < TARGET_P50_MS,
                    "requests_per_s": s["requests_per_s"] > TARGET_RPS,
                }
                for s in scenarios
            },
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    for s in scenarios:
        by_round = ", ".join(format(r["p50_ms"], ".2f") for r in s["per_round"])
        print(
            f"{s['clients']:>2} clients, median of {s['rounds']} rounds: p50 {s['p50_ms']:.2f} ms, "
            f"p99 {s['p99_ms']:.2f} ms, {s['requests_per_s']:.0f} req/s, server CPU "
            f"{s['server_cpu_ms_per_request']:.2f} ms/request, statuses {s['statuses']}; p50 by "
            f"round {by_round} ms"
        )
    print(
        f"fsync in {database.parent}: p50 {fsync_ms:.2f} ms; bare SQLite commit p50 "
        f"{commit_ms['FULL']:.2f} ms (FULL), {commit_ms['NORMAL']:.3f} ms (NORMAL)"
    )
    for s, b in zip(scenarios, bare_scenarios, strict=True):
        print(
            f"{b['clients']:>2} clients, bare FastAPI: p50 {b['p50_ms']:.2f} ms, "
            f"{b['requests_per_s']:.0f} req/s, server CPU {b['server_cpu_ms_per_request']:.2f} "
            f"ms/request; service / bare: p50 x{s['p50_ms'] / b['p50_ms']:.2f}, req/s "
            f"x{s['requests_per_s'] / b['requests_per_s']:.2f}"
        )
    print(f"GET /healthz floor: p50 {floor['p50_ms']:.2f} ms, {floor['requests_per_s']:.0f} req/s")
    print(
        f"bare predict p50 {bare['checkpoint_predict']['p50_ms'] * 1000:.0f} us, predict_plan "
        f"{bare['checkpoint_predict_plan']['p50_ms'] * 1000:.0f} us; advisor p50 "
        f"{bare['advisor_without_http_or_db']['p50_ms'] * 1000:.0f} us; stored {stored}/{sent} "
        f"(warm-up statuses {dict(sorted(warm_statuses.items()))})"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
