"""The recommender service: ``create_app()`` builds it, ``app`` is the one uvicorn serves.

Start-up (the lifespan) runs the database migrations, loads the checkpoints and the rule-based
baseline; nothing is loaded at import, so a test can build a second app on another database or
models folder in the same process.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import torch
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.staticfiles import StaticFiles

from app.api import errors, metrics, openapi
from app.api.deps import keys_configured
from app.api.routes import feedback, health, history, models, pages, recommend
from app.core import limits
from app.core.config import Settings
from app.core.logging import RequestLog, configure_access_log
from app.db.session import Database
from app.db.writer import RecommendationWriter
from app.services import kernels
from app.services.advisor import Advisor
from app.services.registry import FleetError, ModelRegistry

log = logging.getLogger("app")
STATIC_DIR = Path(__file__).resolve().parent / "static"

DESCRIPTION = """Decision support for changing disc cutters on a TBM (TunnRL-CC).

`POST /recommend` answers a cutterhead state with a trained policy's plan, scored by the
simulation's reward (eq. 4-6) next to the best rule-based plan, and stores it; operators'
feedback (`POST /feedback`) is exported for retraining. When the service runs with
`TBM_API_KEY`, every write (`POST /recommend` included) and every read of operators' names and
comments (feedback, export, recommendation history) needs a key in `X-API-Key`; a wrong key is
refused like a missing one (401). The operations that need it declare it. Prometheus metrics:
`GET /metrics`.
"""


def _configure_logging(level: str) -> None:
    log.setLevel(level)
    if not log.handlers:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        log.addHandler(handler)
        log.propagate = False


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: Settings = app.state.settings
    # One thread per forward pass: the networks are small and requests run in parallel.
    torch.set_num_threads(settings.torch_threads)
    database = Database(settings.database_url, settings.sqlite_synchronous)
    try:
        database.migrate()
    except Exception:
        log.exception("cannot prepare the database at %s", database.engine.url)
        database.dispose()
        raise
    registry = ModelRegistry(settings.models_dir, settings.active_model, settings.fleet)
    try:
        registry.reload(strict=True)
    except FleetError as err:
        # A TBM mapped to a model that is not there would be answered by another machine's
        # model: the service does not start.
        log.error("%s", err)
        database.dispose()
        raise
    # The kernels compile or load on first use: pay it here, not in the first request.
    kernels.warm_up()
    try:
        advisor = Advisor(settings.rule_settings)
    except ValueError as err:
        log.error("TBM_RULE_SETTINGS: %s", err)
        database.dispose()
        raise
    app.state.database = database
    app.state.registry = registry
    app.state.advisor = advisor
    app.state.writer = RecommendationWriter(database)
    log.info(
        "serving with database %s, models from %s, baselines: %s",
        database.engine.url.render_as_string(hide_password=True),
        settings.models_dir,
        ", ".join(
            f"{model_id}: {advisor.baseline_for(checkpoint).name}"
            for model_id, checkpoint in sorted(registry.current.models.items())
        )
        or "none",
    )
    _log_access(settings)
    try:
        yield
    finally:
        app.state.writer.close()
        database.dispose()


def _log_access(settings: Settings) -> None:
    if not keys_configured(settings):
        # Fine for `make run` on a laptop; anywhere else anyone who reaches the port can post
        # strokes for a real machine and read every operator's name and comment.
        log.warning(
            "TBM_API_KEY is not set: every route is open, writes and the reads of operators' "
            "names and comments included; set TBM_API_KEY wherever others can reach the port"
        )
        return
    roles = [
        name.removesuffix("_key")
        for name in ("recommend_key", "operator_key", "reader_key")
        if getattr(settings, name) is not None
    ]
    log.info(
        "TBM_API_KEY is set: every write and every read of feedback or recommendation history "
        "needs X-API-Key; role keys: %s",
        ", ".join(roles) or "none",
    )


def create_app(settings: Settings | None = None) -> FastAPI:
    """A new app; ``settings`` default to a fresh read of the environment (TBM_*)."""
    settings = settings if settings is not None else Settings()
    _configure_logging(settings.log_level)
    configure_access_log(settings.log_level)
    app = FastAPI(
        title="TBM cutter advisor",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.settings = settings
    errors.install(app)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Content-Type", "X-API-Key"],
        )
    for module in (recommend, feedback, models, health, history, pages):
        app.include_router(module.router)
    # The operator page's own CSS and ES modules; nothing is fetched from elsewhere.
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    metrics.install(app)
    # Added last, so outermost: even a refused oversized body gets its log line and request id.
    limits.install(app, settings.max_body_bytes)
    openapi.install(app, settings)
    app.add_middleware(RequestLog)
    return app


app = create_app()
