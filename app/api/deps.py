"""Dependencies of the routes, as ``Annotated`` aliases."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security, status
from fastapi.security import APIKeyHeader

from app.core.config import Settings
from app.db.session import Database
from app.db.writer import RecommendationWriter
from app.services.advisor import Advisor
from app.services.registry import ModelRegistry

# The getters are async: FastAPI runs a plain ``def`` dependency in a worker thread, and a
# thread handoff costs more than the whole recommendation on busy cores.


async def get_app_settings(request: Request) -> Settings:
    """The settings this app was built with (``create_app``), not the process-wide cached ones:
    two apps in one process keep their own. Not done with ``app.dependency_overrides``: while
    that mapping is non-empty FastAPI rebuilds every dependency of every request (about 2 ms)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


async def get_database(request: Request) -> Database:
    return request.app.state.database


async def get_registry(request: Request) -> ModelRegistry:
    return request.app.state.registry


async def get_advisor(request: Request) -> Advisor:
    return request.app.state.advisor


async def get_writer(request: Request) -> RecommendationWriter:
    return request.app.state.writer


@dataclass(frozen=True, slots=True)
class RecommendServices:
    database: Database
    registry: ModelRegistry
    advisor: Advisor
    writer: RecommendationWriter


async def get_recommend_services(request: Request) -> RecommendServices:
    """All that ``POST /recommend`` needs in one dependency: FastAPI solves each dependency per
    request (a recursive walk with its own bookkeeping), and the hot route had four."""
    state = request.app.state
    return RecommendServices(state.database, state.registry, state.advisor, state.writer)


DatabaseDep = Annotated[Database, Depends(get_database)]
WriterDep = Annotated[RecommendationWriter, Depends(get_writer)]
RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
AdvisorDep = Annotated[Advisor, Depends(get_advisor)]
RecommendServicesDep = Annotated[RecommendServices, Depends(get_recommend_services)]

api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="Needed by write endpoints when the service runs with TBM_API_KEY.",
)


async def require_api_key(
    settings: SettingsDep, api_key: Annotated[str | None, Security(api_key_header)]
) -> None:
    expected = settings.api_key
    if expected is None:
        return
    # Constant-time comparison so the key cannot be guessed from response timings.
    if api_key is None or not hmac.compare_digest(
        api_key.encode("utf-8"), expected.get_secret_value().encode("utf-8")
    ):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong X-API-Key header",
            headers={"WWW-Authenticate": "X-API-Key"},
        )


WriteAccess = Depends(require_api_key)
