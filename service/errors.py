"""Error responses: one JSON shape (:class:`service.models.ErrorResponse`) for every error, no tracebacks.

Raise :class:`ApiError` in a route; request validation errors (pydantic's and
:class:`service.validation.InvalidRequest`) become 422 with per-field details.
Unexpected exceptions are turned into a 500 by :mod:`service.middleware`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .logs import request_id
from .models import DISTURBANCE_TYPES, UNION_TAGS, ErrorItem, ErrorResponse
from .validation import InvalidRequest, Loc, field_path

__all__ = ["MAX_ERRORS", "ApiError", "ERROR_RESPONSES", "error_response", "install_handlers"]

MAX_ERRORS = 50
"""A 422 lists at most this many fields (the message gives the total)."""

_CODES = {400: "bad_request", 401: "unauthorized", 404: "not_found", 405: "method_not_allowed",
          413: "payload_too_large", 415: "unsupported_media_type", 422: "validation_error",
          429: "rate_limited", 500: "internal_error", 503: "unavailable", 504: "timeout"}


class ApiError(Exception):
    """An error response: HTTP ``status``, a stable ``code``, a human ``message``, extra ``headers``."""

    def __init__(self, status: int, code: str, message: str, headers: Mapping[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = dict(headers or {})


def error_response(status: int, code: str, message: str, detail: list[dict[str, Any]] | None = None,
                   headers: Mapping[str, str] | None = None) -> JSONResponse:
    items = None if detail is None else [ErrorItem.model_validate(d) for d in detail]
    body = ErrorResponse(code=code, message=message, request_id=request_id.get(), detail=items)
    return JSONResponse(body.model_dump(exclude_none=True), status_code=status, headers=headers)


def _strip_tags(loc: Loc) -> Loc:
    """Drop the union tags pydantic inserts into a location (a disturbance's type right after it)."""
    return tuple(part for i, part in enumerate(loc) if not (
        part in UNION_TAGS or (i > 0 and loc[i - 1] == "disturbance" and part in DISTURBANCE_TYPES)))


def _item(loc: Loc, msg: str, kind: str) -> dict[str, Any]:
    path = field_path(loc) or "body"      # an error of the body as a whole (not JSON, a duplicate key)
    if path and not msg.startswith(path + ":"):
        msg = f"{path}: {msg}"
    return {"loc": ["body", *loc], "field": path, "msg": msg, "type": kind}


def _unprocessable(items: list[dict[str, Any]], total: int) -> JSONResponse:
    """The 422: the first :data:`MAX_ERRORS` items in ``detail``, the total count in the message."""
    message = "; ".join(i["msg"] for i in items[:3]) + (f" (and {total - 3} more)" if total > 3 else "")
    return error_response(422, "validation_error", message, items[:MAX_ERRORS])


# Starlette types a handler's exception as ``Exception``; each handler is registered for one class.

async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = exc.errors()
    items = []
    for err in errors[:MAX_ERRORS]:
        loc = tuple(err.get("loc", ()))
        if loc[:1] == ("body",):
            loc = loc[1:]
        items.append(_item(_strip_tags(loc), err.get("msg", "invalid"), err.get("type", "value_error")))
    return _unprocessable(items, len(errors))


async def _invalid_request(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, InvalidRequest)
    return _unprocessable([_item(tuple(e["loc"]), e["msg"], e["type"]) for e in exc.errors[:MAX_ERRORS]],
                          len(exc.errors))


async def _api_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ApiError)
    return error_response(exc.status, exc.code, exc.message, headers=exc.headers)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    code = _CODES.get(exc.status_code, "error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    return error_response(exc.status_code, code, message, headers=getattr(exc, "headers", None))


def install_handlers(app: FastAPI) -> None:
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(InvalidRequest, _invalid_request)
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)


ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorResponse, "description": "Missing or wrong bearer token (when auth is on)."},
    413: {"model": ErrorResponse, "description": "The body is over max_body_bytes."},
    415: {"model": ErrorResponse, "description": "The body is not JSON (Content-Type)."},
    422: {"model": ErrorResponse, "description": "Invalid request; `detail` names each field at fault."},
    429: {"model": ErrorResponse, "description": "A per-client limit (requests per second, computations in "
                                                 "flight) is reached; retry after `Retry-After` seconds."},
    503: {"model": ErrorResponse, "description": "The queue is full; retry after `Retry-After` seconds."},
}
"""The error responses every computing endpoint documents."""
