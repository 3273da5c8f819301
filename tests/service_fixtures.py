"""What the service test folders share: an environment that only holds the spaces (for building
SB3 agents whose weights are set by hand), dropping the service's tables between database tests,
and the loopback-server helpers of ``bench/serving.py`` (one definition for benchmarks and
tests). Used by tests/app, tests/web and tests/reliability. Named so that no test folder's own
module shadows it."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

_BENCH = Path(__file__).resolve().parents[1] / "bench"
if str(_BENCH) not in sys.path:
    # Appended, not prepended: the scripts in bench/ must not shadow installed modules.
    sys.path.append(str(_BENCH))

from serving import free_port, stop, vm_rss_kib, wait_ready  # noqa: E402

__all__ = ["SpacesOnly", "drop_service_tables", "free_port", "stop", "vm_rss_kib", "wait_ready"]

SERVICE_TABLES = ("feedback", "recommendations", "alembic_version")


class SpacesOnly(gym.Env):
    """Only the spaces, for building an SB3 agent whose weights are then set by hand."""

    def __init__(self, obs_size: int, n_cutters: int | None = None) -> None:
        n_cutters = obs_size if n_cutters is None else n_cutters
        self.observation_space = gym.spaces.Box(0.0, 1.0, (obs_size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_cutters * n_cutters,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):  # pragma: no cover - never stepped
        return np.ones(self.observation_space.shape, dtype=np.float32), {}

    def step(self, action):  # pragma: no cover - never stepped
        raise NotImplementedError


def drop_service_tables(url: str) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(url)
    try:
        with engine.begin() as conn:
            for table in SERVICE_TABLES:
                conn.execute(text(f"DROP TABLE IF EXISTS {table} CASCADE"))
    finally:
        engine.dispose()
