"""CPU work of a request off the event loop: a small, bounded thread pool, and a route class that parses
and validates the JSON body there.

The event loop only moves bytes: JSON decoding, pydantic validation, the
cross-field checks and their linear programs (:mod:`service.validation`),
building 422 bodies and serializing results all run in :class:`Offload`'s
threads, so ``/healthz`` answers while a large or malformed body is handled.
The pool is bounded (``request_threads`` threads; excess work waits in its
queue), so a burst of heavy bodies cannot start unbounded threads.
"""

from __future__ import annotations

import asyncio
import functools
import gc
import json
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute

__all__ = ["JSONBodyRoute", "Offload", "json_response"]

T = TypeVar("T")


class Offload:
    """``await offload.run(fn, *args)``: ``fn(*args)`` in one of ``threads`` worker threads."""

    def __init__(self, threads: int) -> None:
        self._threads = threads
        self._pool: ThreadPoolExecutor | None = None

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        if self._pool is None:        # started on first use (again after a shutdown: an app restarted)
            self._pool = ThreadPoolExecutor(max_workers=self._threads, thread_name_prefix="request-cpu")
        return await asyncio.get_running_loop().run_in_executor(self._pool, functools.partial(fn, *args))

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def json_response(content: Any, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A JSON response rendered now (call it through :meth:`Offload.run` for large content)."""
    return JSONResponse(content, status_code=status_code, headers=headers)


def _is_json(request: Request) -> bool:
    kind = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    return kind == "application/json" or (kind.startswith("application/") and kind.endswith("+json"))


class _GCPause:
    """Cyclic garbage collection paused while any thread decodes and validates a body.

    A decoded body is acyclic, yet decoding or validating one of a million small lists set off
    repeated full collections, 70-90% of the time, inside single C calls that hold the GIL (the
    loop stalled 1.0-2.6 s for three such bodies).  Paused, nothing is missed: the next
    collection runs as soon as the last parser finishes, and while parsers overlap without a
    break, the young objects are collected once every ``max_pause_s``.
    """

    max_pause_s = 1.0

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._holders = 0
        self._resume = False
        self._since = 0.0

    def __enter__(self) -> None:
        with self._lock:
            if self._holders == 0:
                self._resume = gc.isenabled()
                self._since = time.monotonic()
                gc.disable()
            self._holders += 1

    def __exit__(self, *exc: object) -> None:
        with self._lock:
            self._holders -= 1
            if self._holders == 0 and self._resume:
                gc.enable()
            elif self._resume and time.monotonic() - self._since > self.max_pause_s:
                self._since = time.monotonic()
                gc.collect(0)


_gc_pause = _GCPause()


def _parse(body: bytes, field: Any) -> Any:
    """Decode ``body`` and validate it as FastAPI would (``field`` is the route's body field);
    FastAPI's :class:`RequestValidationError` when invalid, so the 422 is the same."""
    with _gc_pause:
        return _decode_and_validate(body, field)


def _decode_and_validate(body: bytes, field: Any) -> Any:
    try:
        data = json.loads(body)
    except json.JSONDecodeError as exc:
        raise RequestValidationError([{"type": "json_invalid", "loc": ("body", exc.pos), "msg": "JSON decode error",
                                       "input": {}, "ctx": {"error": exc.msg}}]) from None
    except UnicodeDecodeError:
        raise RequestValidationError([{"type": "json_invalid", "loc": ("body",), "msg": "the body is not UTF-8",
                                       "input": {}}]) from None
    value, errors = field.validate(data, {}, loc=("body",))
    if errors:
        raise RequestValidationError(errors)
    return value


class JSONBodyRoute(APIRoute):
    """An :class:`~fastapi.routing.APIRoute` whose JSON body is decoded and validated in the offload pool.

    The validated model is handed to FastAPI as the already-decoded body (an instance of the
    body's model, or of a member of a union of models, passes FastAPI's own validation as is),
    so the OpenAPI document and the endpoint's signature are unchanged.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        field = self.body_field
        if field is None:
            return handler

        async def parse_then_handle(request: Request) -> Response:
            body = await request.body()
            if body and _is_json(request):
                offload: Offload = request.app.state.offload
                request._json = await offload.run(_parse, body, field)
            return await handler(request)

        return parse_then_handle
