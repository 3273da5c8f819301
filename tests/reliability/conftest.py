"""Fixtures of the reliability tests: tiny checkpoints, database URLs on both backends, apps
in this process with their log lines captured, and the figures each test reports.

With ``TBM_RELIABILITY_SUMMARY_DIR`` set, ``figures(name, {...})`` writes ``<name>.json``
there; ``bench/reliability_summary.py`` runs this folder that way and gathers the figures
quoted in ``docs/reliability.md``.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from fastapi.testclient import TestClient
from reliability_support import build_models
from service_fixtures import app_clients, drop_service_tables

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def rel_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_models(tmp_path_factory.mktemp("rel-models"))


def postgres_url_or_skip() -> str:
    url = os.environ.get("TBM_TEST_POSTGRES_URL")
    if not url:
        pytest.skip("TBM_TEST_POSTGRES_URL is not set")
    return url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def backend_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A fresh SQLite file, or the PostgreSQL test database with the service tables dropped."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'service.sqlite'}"
        return
    url = postgres_url_or_skip()
    drop_service_tables(url)
    yield url
    drop_service_tables(url)


class LogCapture(logging.Handler):
    """Every record of every logger at DEBUG and up, formatted, while installed."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []
        self.lines: list[str] = []
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)
        self.lines.append(self.format(record))


@pytest.fixture
def log_capture() -> Iterator[LogCapture]:
    # "app" and "app.access" do not propagate to the root logger, so the handler goes on each.
    handler = LogCapture()
    names = ["", "app", "app.access", "uvicorn", "uvicorn.error", "uvicorn.access", "sqlalchemy"]
    loggers = [logging.getLogger(name) for name in names]
    saved = [logger.level for logger in loggers]
    for logger in loggers:
        logger.addHandler(handler)
    logging.getLogger().setLevel(logging.DEBUG)
    try:
        yield handler
    finally:
        for logger, level in zip(loggers, saved, strict=True):
            logger.removeHandler(handler)
            logger.setLevel(level)


@pytest.fixture
def make_app(rel_models: Path, tmp_path: Path) -> Iterator[Callable[..., TestClient]]:
    """Start an app in this process (lifespan run); all are shut down after the test."""
    with app_clients(rel_models, f"sqlite:///{tmp_path / 'app.sqlite'}") as start:
        yield start


@pytest.fixture
def figures() -> Callable[[str, dict], None]:
    folder = os.environ.get("TBM_RELIABILITY_SUMMARY_DIR")

    def record(name: str, values: dict) -> None:
        if not folder:
            return
        Path(folder).mkdir(parents=True, exist_ok=True)
        path = Path(folder) / f"{name}.json"
        path.write_text(json.dumps(values, indent=2, sort_keys=True) + "\n", encoding="utf-8")

    return record
