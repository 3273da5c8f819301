"""Helpers of the reliability tests: tiny checkpoints, a real uvicorn on loopback, table
snapshots. Named ``reliability_support`` (not ``support``) because test folders without
``__init__.py`` share one module namespace."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from sqlalchemy import create_engine, inspect, text

from tbmsim.checkpoint import save_checkpoint
from tbmsim.config import SiteConfig

ROOT = Path(__file__).resolve().parents[2]
SMALL_SITE = SiteConfig(cutterhead_diameter=1.0)
SMALL_N = SMALL_SITE.n_cutters
DEFAULT_N = SiteConfig().n_cutters
ACTIVE_ID = "rel-active"
SMALL_ID = "rel-small"
API_KEY = "rel-Key-7f3a9c1e-do-not-log"
TABLES = ("recommendations", "feedback")


class _Spaces(gym.Env):
    def __init__(self, n: int) -> None:
        self.observation_space = gym.spaces.Box(0.0, 1.0, (n,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n * n,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):  # pragma: no cover - never stepped
        return np.ones(self.observation_space.shape, dtype=np.float32), {}

    def step(self, action):  # pragma: no cover - never stepped
        raise NotImplementedError


def save_fixed_model(folder: Path, model_id: str, site: SiteConfig, replace: int | None) -> None:
    """A TD3 checkpoint whose actor ignores the state and replaces one cutter (or idles)."""
    from stable_baselines3 import TD3

    n = site.n_cutters
    model = TD3("MlpPolicy", _Spaces(n), policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    last = model.policy.actor.mu[-2]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-5.0)
        if replace is not None:
            last.bias[replace * n + replace] = 5.0
    save_checkpoint(
        model,
        folder / model_id,
        model_id=model_id,
        net_arch=[16],
        activation="relu",
        site_config=site.model_dump(),
        preset={"algorithm": "TD3", "net_arch": [16]},
        preset_name="test-tiny",
        seeds=[0],
        timesteps=0,
    )


def build_models(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    save_fixed_model(root, ACTIVE_ID, SiteConfig(), replace=DEFAULT_N - 1)
    save_fixed_model(root, SMALL_ID, SMALL_SITE, replace=None)
    (root / "DEFAULT").write_text(f"{ACTIVE_ID}\n", encoding="utf-8")
    return root


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(
    port: int,
    database_url: str,
    models_dir: Path,
    log_path: Path,
    uvicorn_args: tuple[str, ...] = ("--no-access-log",),
    **env: str,
) -> subprocess.Popen:
    """``uvicorn app.main:app`` on 127.0.0.1 only; its stderr (the JSON lines) go to a file."""
    environment = {
        **os.environ,
        "TBM_MODELS_DIR": str(models_dir),
        "TBM_DATABASE_URL": database_url,
        "TBM_LOG_LEVEL": "INFO",
        **env,
    }
    environment.pop("TBM_ACTIVE_MODEL", None)
    if "TBM_API_KEY" not in env:
        environment.pop("TBM_API_KEY", None)
    log = log_path.open("ab")
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1",
             "--port", str(port), "--workers", "1", *uvicorn_args],
            cwd=ROOT,
            env=environment,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    finally:
        log.close()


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


def stop(process: subprocess.Popen, grace: float = 20.0) -> None:
    """SIGTERM (uvicorn drains and commits), SIGKILL if it does not exit in time."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=10)


def vm_rss_kib(pid: int) -> int | None:
    """Resident set size from /proc (psutil is not installed)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def snapshot(database_url: str) -> dict[str, list[tuple[Any, ...]]]:
    """Every row of the service's tables, ordered by primary key, for before/after equality."""
    engine = create_engine(database_url)
    try:
        with engine.connect() as conn:
            present = set(inspect(conn).get_table_names())
            rows = {}
            for table in TABLES:
                if table not in present:
                    rows[table] = []
                    continue
                result = conn.execute(text(f"SELECT * FROM {table} ORDER BY id"))
                rows[table] = [tuple(_plain(v) for v in row) for row in result]
            return rows
    finally:
        engine.dispose()


def _plain(value: Any) -> Any:
    # JSON columns come back as text on SQLite and as objects on PostgreSQL.
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else value


def drop_tables(database_url: str) -> None:
    engine = create_engine(database_url)
    try:
        with engine.begin() as conn:
            for table in ("feedback", "recommendations", "alembic_version"):
                conn.execute(text(f"DROP TABLE IF EXISTS {table} CASCADE"))
    finally:
        engine.dispose()
