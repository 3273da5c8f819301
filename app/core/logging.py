"""One JSON line per request on the ``app.access`` logger, with a request id.

The line holds the request id (the client's ``X-Request-ID`` when it is a sane token, else a
new one; returned in the response either way), method, path without the query string, status,
latency and the model that answered, where there is one. It never holds headers, query strings
or bodies: the API key travels in a header, and bodies carry cutter vectors and operators' text.

Routes name the model with :func:`note_model`. The note goes into a dict that the middleware
puts in a context variable: a sync route runs in a worker thread on a copy of the context, so
setting the variable there would not be seen here, but the dict it points to is shared.
"""

from __future__ import annotations

import json
import logging
import re
import time
import uuid
from contextvars import ContextVar
from datetime import UTC, datetime
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

ACCESS_LOGGER = "app.access"
REQUEST_ID_HEADER = "X-Request-ID"
# Anything else (newlines, quotes, kilobytes of text) could forge or bloat log lines.
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")

_current: ContextVar[dict[str, Any] | None] = ContextVar("tbm_request", default=None)
access_log = logging.getLogger(ACCESS_LOGGER)


def note_model(model_id: str) -> None:
    """Record which model answers the current request (no-op outside a request)."""
    info = _current.get()
    if info is not None:
        info["model_id"] = model_id


def current_request_id() -> str | None:
    info = _current.get()
    return None if info is None else info["request_id"]


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", None)
        line = {
            "ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname.lower(),
            "logger": record.name,
            **(fields if isinstance(fields, dict) else {"message": record.getMessage()}),
        }
        return json.dumps(line, separators=(",", ":"), default=str)


def configure_access_log(level: str) -> None:
    access_log.setLevel(level)
    if not any(isinstance(h.formatter, JsonFormatter) for h in access_log.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(JsonFormatter())
        access_log.addHandler(handler)
    # Its own handler writes bare JSON; the "app" handler would prefix a text header.
    access_log.propagate = False
    # This line replaces uvicorn's text access line, which would make two lines per request
    # and carries the query string (operator names, say). uvicorn sets up its loggers before
    # it imports the app, so this holds for `uvicorn app.main:app` with or without workers.
    logging.getLogger("uvicorn.access").setLevel(logging.WARNING)


def _request_id(scope: Scope) -> str:
    for name, value in scope["headers"]:
        if name == b"x-request-id":
            candidate = value.decode("latin-1")
            if _REQUEST_ID.match(candidate):
                return candidate
            break
    return uuid.uuid4().hex


class RequestLog:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        request_id = _request_id(scope)
        info: dict[str, Any] = {"request_id": request_id, "model_id": None}
        token = _current.set(info)
        status_code = 500

        async def send_with_id(message: Message) -> None:
            nonlocal status_code
            if message["type"] == "http.response.start":
                status_code = message["status"]
                headers = [(k, v) for k, v in message.get("headers", []) if k != b"x-request-id"]
                headers.append((b"x-request-id", request_id.encode("latin-1")))
                message = {**message, "headers": headers}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            _current.reset(token)
            if access_log.isEnabledFor(logging.INFO):
                fields = {
                    "event": "request",
                    "request_id": request_id,
                    "method": scope["method"],
                    "path": scope["path"][:256],
                    "status": status_code,
                    "latency_ms": round((time.perf_counter() - start) * 1000, 3),
                    "model_id": info["model_id"],
                }
                access_log.info("request", extra={"fields": fields})
