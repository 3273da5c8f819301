"""Dependencies of the routes, as ``Annotated`` aliases."""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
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


DatabaseDep = Annotated[Database, Depends(get_database)]
WriterDep = Annotated[RecommendationWriter, Depends(get_writer)]
RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]
AdvisorDep = Annotated[Advisor, Depends(get_advisor)]

api_key_header = APIKeyHeader(
    name="X-API-Key",
    auto_error=False,
    description="Needed, when the service runs with TBM_API_KEY, by every write and by the "
    "reads that hold operators' names and comments. TBM_API_KEY opens everything; the role "
    "keys TBM_RECOMMEND_KEY, TBM_OPERATOR_KEY and TBM_READER_KEY open their own part.",
)

# Which configured keys open which part of the API. The TBM's software only recommends; an
# operator also gives feedback and reads it back (the page needs all three); a reader reads.
SCOPES: dict[str, tuple[str, ...]] = {
    "recommend": ("api_key", "recommend_key", "operator_key"),
    "feedback": ("api_key", "operator_key"),
    "read": ("api_key", "operator_key", "reader_key"),
    "admin": ("api_key",),
}


def keys_configured(settings: Settings) -> bool:
    """Access control is on exactly when TBM_API_KEY is set (the role keys need it)."""
    return settings.api_key is not None


def _key_opens(settings: Settings, scope: str, presented: str | None) -> bool:
    if presented is None:
        return False
    sent = presented.encode("utf-8")
    granted = False
    for name in SCOPES[scope]:
        expected = getattr(settings, name)
        if expected is not None:
            # Constant-time comparison, and no early exit, so that response timings tell
            # neither the key nor which of the keys matched.
            granted |= hmac.compare_digest(sent, expected.get_secret_value().encode("utf-8"))
    return granted


def _check_key(settings: Settings, scope: str, api_key: str | None) -> None:
    if not keys_configured(settings):
        return
    # A wrong key is refused exactly like a missing one: 401, same body.
    if not _key_opens(settings, scope, api_key):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            detail="missing or wrong X-API-Key header",
            headers={"WWW-Authenticate": "X-API-Key"},
        )


def _require(scope: str) -> Callable[..., Awaitable[None]]:
    async def require_key(
        settings: SettingsDep, api_key: Annotated[str | None, Security(api_key_header)]
    ) -> None:
        _check_key(settings, scope, api_key)

    require_key.__name__ = f"require_{scope}_key"
    return require_key


async def get_recommend_services(
    request: Request, api_key: Annotated[str | None, Security(api_key_header)]
) -> RecommendServices:
    """All that ``POST /recommend`` needs in one dependency, the recommend key's check
    included: FastAPI solves each dependency per request (a recursive walk with its own
    bookkeeping, about 0.15 ms for the access check's three and this one), and this is the hot
    route. The key is read through ``api_key_header``, so the spec declares it as for the
    routes with ``RecommendAccess``."""
    state = request.app.state
    _check_key(state.settings, "recommend", api_key)
    return RecommendServices(state.database, state.registry, state.advisor, state.writer)


RecommendServicesDep = Annotated[RecommendServices, Depends(get_recommend_services)]
RecommendAccess = Depends(_require("recommend"))
FeedbackAccess = Depends(_require("feedback"))
ReadAccess = Depends(_require("read"))
AdminAccess = Depends(_require("admin"))
