"""What the service benchmarks share: picking (or standing in for) a model, starting and
stopping a uvicorn on loopback, request states, latency percentiles, /proc readings.

Imported by ``bench/load.py`` and ``bench/recommend_latency.py``, which put the repository root
on ``sys.path`` first (they run as scripts: ``python bench/NAME.py``), and by the service tests
through ``tests/service_fixtures.py``.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

from tbmsim.checkpoint import Checkpoint, scan_models
from tbmsim.config import SiteConfig
from trainer.agents import save_checkpoint

__all__ = [
    "cpu_seconds",
    "post_bytes",
    "read_response",
    "free_port",
    "start_service",
    "make_stand_in",
    "percentiles",
    "pick_model",
    "states",
    "stop",
    "vm_rss_kib",
    "wait_ready",
]


def percentiles(samples_s: list[float]) -> dict[str, float | int]:
    if not samples_s:
        return {"count": 0}
    ms = np.asarray(samples_s) * 1000.0
    return {
        "count": len(samples_s),
        "p50_ms": float(np.percentile(ms, 50)),
        "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "max_ms": float(ms.max()),
    }


def make_stand_in(folder: Path) -> Checkpoint:
    """An untrained TD3 of the cpu-td3 preset's size: latency does not depend on the weights."""
    from stable_baselines3 import TD3

    from tbmsim.env import CutterChangingEnv
    from trainer.presets import load_preset

    name, preset = load_preset("cpu-td3")
    env = CutterChangingEnv()
    model = TD3(
        "MlpPolicy", env, seed=0, device="cpu", **preset.algorithm_kwargs(env.action_space.shape[0])
    )
    return save_checkpoint(
        model,
        folder / "stand-in-cpu-td3",
        model_id="stand-in-cpu-td3",
        net_arch=list(preset.net_arch),
        critic_arch=list(preset.critic_arch or preset.net_arch),
        activation=preset.activation,
        site_config=SiteConfig().model_dump(),
        preset=preset.model_dump(mode="json"),
        preset_name=name,
        seeds=[0],
        timesteps=0,
    )


def pick_model(models_dir: Path, model_id: str | None) -> Checkpoint | None:
    """The named model, else the one in ``models/DEFAULT``, else the newest; None if none."""
    loaded, errors = scan_models(models_dir)
    for folder, message in errors.items():
        print(f"skipping {folder}: {message}", file=sys.stderr)
    if model_id:
        return loaded.get(model_id)
    default = models_dir / "DEFAULT"
    named = default.read_text().strip() if default.is_file() else ""
    if named in loaded:
        return loaded[named]
    return max(loaded.values(), key=lambda c: c.manifest.created_at) if loaded else None


def states(n_cutters: int, count: int, seed: int) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    life = rng.uniform(0.0, 1.0, (count, n_cutters))
    life[life < 0.05] = 0.0
    return [[round(float(v), 6) for v in row] for row in life]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_ready(port: int, server: subprocess.Popen, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise RuntimeError(f"uvicorn on port {port} exited with {server.returncode}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"uvicorn on port {port} was not ready within {timeout} s")


ROOT = Path(__file__).resolve().parents[1]


def start_service(
    models_dir: Path, database: Path, model_id: str, timeout: float = 120.0
) -> tuple[int, subprocess.Popen]:
    """``uvicorn app.main:app`` on a free loopback port, one worker, without the access line,
    serving ``model_id`` of ``models_dir`` on the SQLite file ``database``, open (no API key);
    returns once it answers ``/readyz`` (stopped again if it never does)."""
    port = free_port()
    env = {
        **os.environ,
        "TBM_MODELS_DIR": str(models_dir),
        "TBM_DATABASE_URL": f"sqlite:///{database}",
        "TBM_ACTIVE_MODEL": model_id,
        "TBM_LOG_LEVEL": "WARNING",
    }
    env.pop("TBM_API_KEY", None)
    server = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "app.main:app", "--port", str(port), "--host",
         "127.0.0.1", "--workers", "1", "--log-level", "warning", "--no-access-log"],
        cwd=ROOT,
        env=env,
    )
    try:
        wait_ready(port, server, timeout=timeout)
    except BaseException:
        stop(server)
        raise
    return port, server


def stop(server: subprocess.Popen, grace: float = 20.0) -> None:
    """SIGTERM (uvicorn drains and commits), SIGKILL if it does not exit in time."""
    if server.poll() is not None:
        return
    server.send_signal(signal.SIGTERM)
    try:
        server.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        server.kill()
        server.wait(timeout=10)


def vm_rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def post_bytes(port: int, path: str, body: dict) -> bytes:
    """One HTTP/1.1 POST of a JSON body, as bytes ready to write on a keep-alive connection."""
    payload = json.dumps(body).encode()
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
        f"Content-Type: application/json\r\nContent-Length: {len(payload)}\r\n\r\n"
    )
    return head.encode() + payload


async def read_response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """Status and body of one HTTP/1.1 response (the service always sends Content-Length)."""
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    length = next(
        (int(h.split(":", 1)[1]) for h in lines[1:] if h.lower().startswith("content-length")),
        0,
    )
    return status, await reader.readexactly(length)

