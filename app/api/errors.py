"""Error bodies: one shape for every 4xx, and validation errors that never echo the input.

FastAPI's default 422 body repeats the offending input; a NaN or infinity in the body (Python's
JSON parser accepts them) then cannot be encoded as JSON and the client gets a 500 instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request, status
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app.schemas import PATTERN_MESSAGES, ErrorMessage

# 401 is not here: app.api.openapi declares it where a key is needed, and only when one is set.
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorMessage, "description": "Unknown model or recommendation."},
    503: {"model": ErrorMessage, "description": "No active model is loaded."},
}


def responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {code: ERROR_RESPONSES[code] for code in codes}


def conflict_response(model: type[BaseModel], description: str) -> dict[int | str, Any]:
    return {409: {"model": model, "description": description}}


class ConflictError(Exception):
    """A 409 whose body is ``body`` (a schema with ``detail`` and what the request collided
    with), not FastAPI's ``{"detail": ...}`` alone."""

    def __init__(self, body: BaseModel) -> None:
        super().__init__(getattr(body, "detail", "conflict"))
        self.body = body


def field_name(loc: Sequence[Any]) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    return ".".join(parts) or "body"


def validation_error(field: Sequence[Any], message: str, kind: str) -> RequestValidationError:
    """A 422 raised by a route for a rule that needs more than the schema (e.g. the model)."""
    return RequestValidationError([{"loc": tuple(field), "msg": message, "type": kind}])


def _clean(errors: Sequence[Any]) -> list[dict[str, Any]]:
    cleaned = []
    for error in errors:
        loc = [p if isinstance(p, int) else str(p) for p in error.get("loc", ())]
        msg = str(error.get("msg", ""))
        if error.get("type") == "json_invalid":
            # loc is ("body", character offset); say so instead of naming a field "21".
            reason = (error.get("ctx") or {}).get("error")
            where = f" at character {loc[1]}" if len(loc) > 1 else ""
            msg = f"malformed JSON{where}" + (f": {reason}" if reason else "")
            loc = ["body"]
        elif error.get("type") == "string_pattern_mismatch":
            # Say the rule in words rather than quoting the regex (the schema has it).
            pattern = (error.get("ctx") or {}).get("pattern")
            msg = PATTERN_MESSAGES.get(pattern, msg)
        cleaned.append({"loc": loc, "msg": msg, "type": str(error["type"])})
    return cleaned


async def on_validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    detail = _clean(exc.errors())
    message = "; ".join(f"{field_name(e['loc'])}: {e['msg']}" for e in detail)
    return JSONResponse(
        status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
        content={"detail": detail, "message": message},
    )


async def on_http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == status.HTTP_400_BAD_REQUEST:
        # FastAPI answers a body it cannot decode at all (not UTF-8, say) with an undocumented
        # 400; to the client it is the same mistake as malformed JSON.
        message = "request body cannot be decoded"
        detail = [{"loc": ["body"], "msg": message, "type": "json_invalid"}]
        return JSONResponse(
            status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
            content={"detail": detail, "message": f"body: {message}"},
        )
    if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
        # Starlette's Allow names the methods of the first route on the path only; /feedback
        # has a GET route and a POST route. RFC 9110 wants every method the resource takes.
        methods = allowed_methods(request)
        if methods:
            exc = StarletteHTTPException(
                exc.status_code, exc.detail, headers={"Allow": ", ".join(methods)}
            )
    return await http_exception_handler(request, exc)


async def on_conflict(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ConflictError)
    return JSONResponse(
        status_code=status.HTTP_409_CONFLICT, content=exc.body.model_dump(mode="json")
    )


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(request: Request) -> list[str]:
    """The methods some route takes on this path, asked of the routes themselves (a route
    matches a request fully only with a method it takes)."""
    routes = request.app.router.routes
    return [
        method
        for method in METHODS
        if any(r.matches({**request.scope, "method": method})[0] == Match.FULL for r in routes)
    ]


def install(app: FastAPI) -> None:
    app.add_exception_handler(ConflictError, on_conflict)
    app.add_exception_handler(RequestValidationError, on_validation_error)
    app.add_exception_handler(StarletteHTTPException, on_http_error)
