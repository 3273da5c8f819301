"""Prometheus metrics (prometheus-fastapi-instrumentator) with the handler name of a path cached.

The instrumentator names each request's handler (``/recommend``, ``/history/{tbm_id}``) by
matching its path against every route of the app, on every request: about a tenth of a
millisecond of CPU, as much as the SQLite read of ``POST /recommend``. The routes do not change
after start-up, so the answer for a (method, root path, path) is kept; the metrics are the
library's own, unchanged. The cache is bounded because paths come from clients (a scan of
random URLs must not grow it without end); past the bound names are computed as before.
"""

from __future__ import annotations

from fastapi import FastAPI
from prometheus_client import CollectorRegistry
from prometheus_fastapi_instrumentator import Instrumentator
from prometheus_fastapi_instrumentator.middleware import PrometheusInstrumentatorMiddleware
from starlette.middleware import Middleware
from starlette.requests import Request

MAX_CACHED_PATHS = 1024


class CachedHandlerMetrics(PrometheusInstrumentatorMiddleware):
    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._handlers: dict[tuple[str, str, str], tuple[str, bool]] = {}

    def _get_handler(self, request: Request) -> tuple[str, bool]:
        scope = request.scope
        key = (scope["method"], scope.get("root_path", ""), scope["path"])
        found = self._handlers.get(key)
        if found is None:
            found = super()._get_handler(request)
            if len(self._handlers) < MAX_CACHED_PATHS:
                self._handlers[key] = found
        return found


def install(app: FastAPI) -> None:
    """Request metrics on every route but ``/metrics``, served at ``GET /metrics``."""
    # A registry per app: two apps in one process must not register the same metrics twice.
    Instrumentator(registry=CollectorRegistry(), excluded_handlers=["/metrics"]).instrument(
        app
    ).expose(app, endpoint="/metrics", include_in_schema=False)
    app.user_middleware = [
        Middleware(CachedHandlerMetrics, *m.args, **m.kwargs)
        if m.cls is PrometheusInstrumentatorMiddleware
        else m
        for m in app.user_middleware
    ]
