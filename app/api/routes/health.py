"""Liveness and readiness probes."""

from __future__ import annotations

import asyncio
import logging

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from app.api.deps import DatabaseDep, RegistryDep
from app.schemas import Health, Readiness

router = APIRouter(tags=["health"])
log = logging.getLogger(__name__)


@router.get("/healthz", response_model=Health, summary="The process is up")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="An active model is loaded and the database answers",
    responses={503: {"model": Readiness, "description": "Not ready; detail says why."}},
)
async def readyz(registry: RegistryDep, database: DatabaseDep) -> Readiness | JSONResponse:
    detail = []
    current = registry.current
    model_loaded = current.active is not None
    if not model_loaded:
        detail.append("no active model is loaded")
    try:
        await asyncio.to_thread(database.ping)
        database_ok = True
    except Exception as err:  # noqa: BLE001 - any failure means "not reachable"
        log.warning("database ping failed: %s", err)
        detail.append(f"database not reachable: {type(err).__name__}")
        database_ok = False
    body = Readiness(
        ready=model_loaded and database_ok,
        model_loaded=model_loaded,
        active_model=current.active_id,
        database=database_ok,
        detail=detail,
    )
    if not body.ready:
        return JSONResponse(status_code=503, content=body.model_dump(mode="json"))
    return body
