"""CPU work of a request: on the event loop when it is small, else in a small, bounded thread pool; and a
route class that decodes (orjson) and validates the JSON body.

A body of at most ``inline_body_bytes`` (a single query is ~1 KB) is decoded,
validated, checked (:mod:`service.validation`) and its answer rendered on the
loop: tens of microseconds, where a hop to a thread and back costs more than
the work.  Anything larger runs in :class:`Offload`'s threads, so ``/healthz``
answers while a large or malformed body is handled.  The pool is bounded
(``request_threads`` threads; excess work waits in its queue), so a burst of
heavy bodies cannot start unbounded threads.

The body must be JSON (``Content-Type`` absent, ``application/json`` or
``application/*+json``; else 415), without duplicate keys (orjson keeps the last
one silently: the keys are counted in the raw bytes and in the decoded value
encoded again),
with integers of at most 4300 digits and nesting at most 1024 deep (orjson's
limit); each of these is a 422 naming the body.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import gc
import inspect
import json
import re
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import orjson
from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute

from .errors import ApiError

__all__ = ["JSONBodyRoute", "Offload", "decode", "json_response"]

T = TypeVar("T")


class Offload:
    """``await offload.run(fn, *args)``: ``fn(*args)`` in one of ``threads`` worker threads;
    ``await offload.run_for(size, fn, *args)``: on the loop when ``size <= inline_bytes``."""

    def __init__(self, threads: int, inline_bytes: int = 0) -> None:
        self._threads = threads
        self.inline_bytes = inline_bytes
        self._pool: ThreadPoolExecutor | None = None

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        if self._pool is None:        # started on first use (again after a shutdown: an app restarted)
            self._pool = ThreadPoolExecutor(max_workers=self._threads, thread_name_prefix="request-cpu")
        # in the request's context: its request id and client (a job is queued for its client from here)
        call = functools.partial(contextvars.copy_context().run, fn, *args)
        return await asyncio.get_running_loop().run_in_executor(self._pool, call)

    async def run_for(self, size: int, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` for work that scales with ``size`` bytes of body: inline if small, else in a thread."""
        if size <= self.inline_bytes:
            return fn(*args)
        return await self.run(fn, *args)

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def json_response(content: Any, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A JSON response rendered now with orjson (call it through :meth:`Offload.run` for large content)."""
    return Response(orjson.dumps(content), status_code=status_code, headers=headers, media_type="application/json")


def _is_json(request: Request) -> bool:
    kind = request.headers.get("content-type", "application/json").split(";")[0].strip().lower()
    return kind == "application/json" or (kind.startswith("application/") and kind.endswith("+json"))


_STRING = re.compile(rb'"(?:[^"\\]++|\\.)*+"\s*+(:?)')
"""A JSON string and, if it is a key, its colon: matched from the first quote on, strings never overlap."""


def _keys(text: bytes) -> int:
    """How many object keys the JSON ``text`` has (each string followed by a colon)."""
    return len(b"".join(_STRING.findall(text)))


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
    value, errors = field.validate(decode(body), {}, loc=("body",))
    if errors:
        raise RequestValidationError(errors)
    return value


def decode(body: bytes) -> Any:
    """The body's JSON value; FastAPI's :class:`RequestValidationError` (a 422 naming the body) for text that
    is not UTF-8 JSON, nesting deeper than 1024, an integer of more than 4300 digits or an object with a
    key twice.  ``NaN``, ``Infinity`` and numbers beyond a double decode (through the standard library),
    so that validation names their field."""
    try:
        data = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        return _decode_slowly(body, exc)
    if _has_duplicates(body, orjson.dumps(data)):
        _decode_slowly(body, None)      # names the key
    return data


def _has_duplicates(body: bytes, written: bytes) -> bool:
    """Whether decoding ``body`` dropped keys, from ``written`` (the decoded value encoded again).

    Without a backslash in the body its strings are written back byte for byte, so the colons
    (keys' and those inside strings) are as many in both exactly when no key was dropped (with its
    value): a count at memory speed.  With escapes the keys themselves are counted.
    """
    if b"\\" not in body:
        return body.count(b":") != written.count(b":")
    return _keys(body) != _keys(written)


def _decode_slowly(body: bytes, error: orjson.JSONDecodeError | None) -> Any:
    """The standard library's decoding, with duplicate keys refused: for what orjson refused (or
    found a duplicate in), to say exactly what is wrong."""

    def unique(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        out = dict(pairs)
        if len(out) < len(pairs):
            seen: set[str] = set()
            key = next(k for k, _ in pairs if k in seen or seen.add(k))     # type: ignore[func-returns-value]
            raise _invalid(f"the body has the key {key[:64]!r} more than once in one object", "duplicate_key")
        return out

    try:
        return json.loads(body, object_pairs_hook=unique)
    except (ValueError, RecursionError) as exc:     # JSONDecodeError, UnicodeDecodeError, the int-digit limit
        reason = error.msg.split(": line")[0] if error is not None else str(exc).split(": line")[0]
        where = f" at character {error.pos}" if error is not None else ""
        raise _invalid(f"the body is not valid JSON{where}: {reason}", "json_invalid") from None


def _invalid(msg: str, kind: str) -> RequestValidationError:
    return RequestValidationError([{"type": kind, "loc": ("body",), "msg": msg, "input": {}}])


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

        direct = _direct_call(self.dependant, field)

        async def parse_then_handle(request: Request) -> Response:
            body = await request.body()
            if body and not _is_json(request):
                raise ApiError(415, "unsupported_media_type", "the body must be JSON (Content-Type: "
                               f"application/json), not {request.headers.get('content-type', '')[:100]!r}")
            request.state.body_size = len(body)
            if not body:
                return await handler(request)
            offload: Offload = request.app.state.offload
            value = await offload.run_for(len(body), _parse, body, field)
            if direct is not None and not request.app.dependency_overrides:     # overrides: FastAPI's to apply
                return await direct(request, value)
            request._json = value
            return await handler(request)

        return parse_then_handle


def _direct_call(dependant: Any, field: Any) -> Callable[[Request, Any], Coroutine[Any, Any, Response]] | None:
    """The endpoint called with its validated body, past FastAPI's per-request dependency machinery (its
    content-type parsing, telemetry hooks and dependency solving: 0.13 ms of the 0.75 ms a small query
    spent in the app), for an async endpoint that returns a :class:`Response` and takes, besides its
    body, only the request and dependencies that themselves take only the request (the app's state).
    Dependencies given to ``include_router`` are not the route's own (FastAPI keeps them on the included
    router) and are not run here: the app gives it only the bearer declaration, which checks nothing.
    None for any other endpoint: FastAPI's own handler serves it."""
    if len(dependant.body_params) != 1 or _takes_more_than_the_request(dependant) \
            or not inspect.iscoroutinefunction(dependant.call):
        return None
    returns = inspect.signature(dependant.call, eval_str=True).return_annotation
    if not (isinstance(returns, type) and issubclass(returns, Response)):
        return None
    deps: list[tuple[str | None, Callable[..., Any], str]] = []
    for dep in dependant.dependencies:
        awaitable = inspect.iscoroutinefunction(dep.call) or inspect.iscoroutinefunction(type(dep.call).__call__)
        if dep.body_params or dep.dependencies or _takes_more_than_the_request(dep) \
                or dep.request_param_name is None or not awaitable:
            return None
        deps.append((dep.name, dep.call, dep.request_param_name))
    endpoint, body_name, request_name = dependant.call, field.name, dependant.request_param_name

    async def call(request: Request, value: Any) -> Response:
        kwargs: dict[str, Any] = {body_name: value}
        if request_name is not None:
            kwargs[request_name] = request
        for name, dep_call, param in deps:
            result = await dep_call(**{param: request})
            if name is not None:
                kwargs[name] = result
        response: Response = await endpoint(**kwargs)
        return response

    return call


def _takes_more_than_the_request(dependant: Any) -> bool:
    """Whether a FastAPI dependant has parameters other than its body, the request and dependencies."""
    return bool(dependant.path_params or dependant.query_params or dependant.header_params
                or dependant.cookie_params or dependant.response_param_name or dependant.websocket_param_name
                or dependant.background_tasks_param_name or dependant.http_connection_param_name
                or dependant.security_scopes_param_name)
