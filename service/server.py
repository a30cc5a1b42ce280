"""The HTTP server: uvicorn with the httptools parser, deadlines for request heads and bodies, a cap on
the bytes unfinished bodies hold, a connection cap that evicts idle connections, and a shutdown bounded
by ``shutdown_grace_s``.

uvicorn alone keeps a connection that sent part of a request forever, and with
httptools accepts heads of any size, so a few thousand silent sockets exhaust
the process's file descriptors and a few hundred stalled 4 MB bodies its
memory.  :class:`GuardedHttp` (one subclass per server, made by :func:`config`)

- closes a connection whose request head is not complete within ``header_timeout_s``
  or is over ``max_header_bytes`` (400);
- answers 408 and closes when a body is not complete within
  ``body_timeout_s + size / min_body_rate`` (its Content-Length, or the bytes so far);
- answers 503 with ``Retry-After`` and closes when the bodies over :data:`SMALL_BODY` not yet
  complete (their Content-Length, or what arrived of a chunked one) would hold more than
  ``max_pending_body_bytes`` together;
- when ``max_connections`` are open, closes the oldest connection still waiting for
  its head to make room, so a well-formed request (a health check) always gets in.

The header count is checked by :mod:`service.middleware` (431).  uvicorn's protocol
classes are not a public API: ``pyproject.toml`` pins uvicorn to the tested range.
This bounds the damage; a deployment still belongs behind a reverse proxy
(see docs/operations.md).
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import gc
import json
import logging
import resource
import socket
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import uvicorn
from fastapi import FastAPI
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .logs import new_request_id
from .settings import Settings

__all__ = ["GuardedHttp", "Server", "bind", "config", "freeze_heap", "return_freed_memory"]

log = logging.getLogger("reachavoid.server")

_SPARE_FDS = 256   # file descriptors kept for the database, the pool's pipes and logs

SMALL_BODY = 64 * 1024
"""Bodies up to this size are not counted against ``max_pending_body_bytes``, so a small request gets in
while large ones fill it (together they hold at most ``max_connections`` times this)."""


@dataclass
class Guard:
    """One server's limits and shared state: the connections waiting for a head, the bytes reserved by
    unfinished bodies."""

    header_timeout_s: float
    max_header_bytes: int
    body_timeout_s: float
    min_body_rate: float
    max_pending_body_bytes: int
    max_body_bytes: int
    max_connections: int
    retry_after_s: int
    pending_bytes: int = 0
    waiting: OrderedDict[int, GuardedHttp] = field(default_factory=OrderedDict)


class GuardedHttp(HttpToolsProtocol):
    """uvicorn's httptools protocol with head and body deadlines, the pending-body cap and eviction."""

    guard: Guard     # set per server by :func:`config`

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._timer: asyncio.TimerHandle | None = None
        self._head_bytes = 0
        self._in_head = True
        self._reserved = 0
        self._body_size: int | None = None      # Content-Length; None for a chunked body
        self._body_got = 0
        self._body_since = 0.0
        super().connection_made(transport)
        if len(self.connections) > self.guard.max_connections:
            self._evict()
        self._wait_for_head()

    def data_received(self, data: bytes) -> None:
        if self._in_head:
            self._head_bytes += len(data)
        super().data_received(data)
        if self._in_head and self._head_bytes > self.guard.max_header_bytes and not self.transport.is_closing():
            self._refuse(400, "bad_request", f"the request head is over {self.guard.max_header_bytes} bytes "
                         "(max_header_bytes)")

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_timer()
        self._release()
        super().connection_lost(exc)

    def on_headers_complete(self) -> None:
        self._in_head = False
        self._stop_timer()
        super().on_headers_complete()
        size = chunked = None
        for name, value in self.headers:
            if name == b"content-length":
                size = int(value) if value.isdigit() else 0
            elif name == b"transfer-encoding":
                chunked = True
        if not size and not chunked:
            return
        self._body_size, self._body_got, self._body_since = size, 0, time.monotonic()
        if size and size > SMALL_BODY and not self._reserve(min(size, self.guard.max_body_bytes + 1)):
            return
        self._timer = self.loop.call_later(self._body_allowance(), self._body_overdue)

    def on_body(self, body: bytes) -> None:
        if self.transport.is_closing():
            return
        super().on_body(body)
        self._body_got += len(body)
        if self._body_size is None and self._body_got > SMALL_BODY:
            self._reserve(self._body_got - self._reserved)

    def on_message_complete(self) -> None:
        super().on_message_complete()
        self._stop_timer()
        self._release()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():        # the next request's head: from now
            self._in_head, self._head_bytes = True, 0
            self._wait_for_head(keep_alive=True)

    # the head

    def _wait_for_head(self, keep_alive: bool = False) -> None:
        """A new connection's head is due within the deadline (between keep-alive requests uvicorn's
        keep-alive timeout closes an idle connection; the deadline starts with the first byte)."""
        self.guard.waiting[id(self)] = self
        if not keep_alive:
            self._timer = self.loop.call_later(self.guard.header_timeout_s, self._head_overdue)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._timer is None and self._in_head:
            self._timer = self.loop.call_later(self.guard.header_timeout_s, self._head_overdue)

    def _head_overdue(self) -> None:
        self._timer = None
        if self._in_head:
            self.guard.waiting.pop(id(self), None)
            self.transport.close()

    def _evict(self) -> None:
        """Close the oldest connection that is still waiting for a request head (never this one)."""
        waiting = self.guard.waiting
        while waiting:
            _, oldest = waiting.popitem(last=False)
            if oldest._in_head and not oldest.transport.is_closing():
                oldest._stop_timer()
                oldest.transport.close()
                return

    # the body

    def _body_allowance(self) -> float:
        """Seconds a body may take from its head: a fixed part plus its size at the minimum rate."""
        size = max(self._body_size or 0, self._body_got)
        return self.guard.body_timeout_s + size / self.guard.min_body_rate - (time.monotonic() - self._body_since)

    def _body_overdue(self) -> None:
        self._timer = None
        left = self._body_allowance()
        if left > 0:            # a chunked body grew since the timer was set: its allowance did too
            self._timer = self.loop.call_later(left, self._body_overdue)
            return
        self._refuse(408, "body_timeout", f"the request body did not arrive within {self.guard.body_timeout_s:g} s "
                     f"plus its size at {self.guard.min_body_rate:g} bytes/s (body_timeout_s, min_body_rate)")

    def _reserve(self, size: int) -> bool:
        """Count ``size`` more bytes against the cap, or refuse the request (503) if they do not fit."""
        guard = self.guard
        if guard.pending_bytes + size > guard.max_pending_body_bytes:
            self._refuse(503, "busy", "the request bodies being received hold too much memory "
                         "(max_pending_body_bytes); retry later", {"Retry-After": str(guard.retry_after_s)})
            return False
        guard.pending_bytes += size
        self._reserved += size
        return True

    def _release(self) -> None:
        self.guard.pending_bytes -= self._reserved
        self._reserved = 0

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.guard.waiting.pop(id(self), None)

    def _refuse(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        """Answer ``status`` in the service's error shape and close, unless a response has begun (then close)."""
        self._stop_timer()
        self._release()
        cycle = None if self._in_head else self.cycle       # the current request's (none before its head)
        if cycle is None or not cycle.response_started:
            rid = new_request_id("")
            body = json.dumps({"code": code, "message": message, "request_id": rid}).encode()
            head = [f"HTTP/1.1 {status} {_REASONS[status]}", "content-type: application/json",
                    f"content-length: {len(body)}", "connection: close", f"x-request-id: {rid}",
                    *(f"{k}: {v}" for k, v in (headers or {}).items())]
            self.transport.write("\r\n".join(head).encode() + b"\r\n\r\n" + body)
            if cycle is not None:
                cycle.response_started = cycle.response_complete = True    # the app's answer goes nowhere
                cycle.disconnected = True
                cycle.message_event.set()
            log.info("refused %d %s", status, code, extra={"status": status, "code": code})
        self.transport.close()


_REASONS = {400: "Bad Request", 408: "Request Timeout", 503: "Service Unavailable"}


def return_freed_memory() -> None:
    """Have glibc's malloc serve buffers of 1 MiB and more from their own mappings, so the memory of
    large request bodies goes back to the system when they are freed (by default the threshold adapts
    upwards to 32 MiB and freed bodies stay in the heap).  No-op without glibc."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        if libc is not None and hasattr(libc, "mallopt"):
            libc.mallopt(-3, 1 << 20)      # M_MMAP_THRESHOLD (a fixed value also stops the adaptation)
    except OSError:
        pass


def freeze_heap() -> None:
    """Collect once, then move every object alive (the imported modules, the app, the pool: about 140,000)
    to the garbage collector's permanent generation, which its full collections do not scan.  A full
    collection of that heap took 70 ms, and stalled every request in flight: clusters of answers
    100 ms late in the load test at concurrency 8.  The same for a worker, after its warm-up
    (:func:`worker.tasks.initialize`)."""
    gc.collect()
    gc.freeze()


def bind(settings: Settings) -> socket.socket:
    """The listening socket (bound before the pool starts, so a port in use is reported at once);
    :class:`OSError` when it cannot be bound."""
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((settings.host, settings.port))
        sock.listen(4096)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


class Server(uvicorn.Server):
    """uvicorn's server, with a shutdown that ends within ``shutdown_grace_s``.

    It notes when shutdown was asked for and, ``stop_reserve_s`` before the grace ends, calls the
    app's ``state.stop_work`` (set by its lifespan): running work is cancelled, so waiting requests
    answer 503 instead of being cut off, and what is left (the pool, the database) fits in the reserve.
    """

    stop_reserve_s = 1.0

    def __init__(self, config: uvicorn.Config, app: FastAPI) -> None:
        super().__init__(config)
        self.fastapi = app

    def handle_exit(self, sig: int, frame: Any) -> None:
        if getattr(self.fastapi.state, "shutdown_asked", None) is None:
            self.fastapi.state.shutdown_asked = time.monotonic()
        super().handle_exit(sig, frame)

    async def shutdown(self, sockets: list[Any] | None = None) -> None:
        state = self.fastapi.state
        asked = getattr(state, "shutdown_asked", None) or time.monotonic()
        grace = self.config.timeout_graceful_shutdown or 0.0
        when = asked + max(grace - self.stop_reserve_s, grace / 2) - time.monotonic()
        stop = getattr(state, "stop_work", None)
        loop = asyncio.get_running_loop()
        # in a thread: each cancelled job is recorded in SQLite (a synced write), not on the loop
        timer = loop.call_later(max(0.0, when), loop.run_in_executor, None, stop) if stop is not None else None
        try:
            await super().shutdown(sockets)
        finally:
            if timer is not None:
                timer.cancel()


def config(app: FastAPI, settings: Settings, **overrides: Any) -> uvicorn.Config:
    """The uvicorn configuration for ``app`` under ``settings`` (``python -m service`` and the tests use it)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    cap = settings.max_connections if soft == resource.RLIM_INFINITY else min(settings.max_connections,
                                                                             max(soft - _SPARE_FDS, 16))
    if cap < settings.max_connections:
        log.warning("max_connections lowered to %d: the open-file limit is %d", cap, soft)
    guard = Guard(settings.header_timeout_s, settings.max_header_bytes, settings.body_timeout_s,
                  settings.min_body_rate, settings.max_pending_body_bytes, settings.max_body_bytes, cap,
                  settings.retry_after_s)
    protocol = type("GuardedHttp", (GuardedHttp,), {"guard": guard})
    options: dict[str, Any] = {
        "host": settings.host, "port": settings.port, "http": protocol, "ws": "none",
        "timeout_graceful_shutdown": settings.shutdown_grace_s, "timeout_keep_alive": 5,
        "log_config": None, "access_log": False, "log_level": settings.log_level, "server_header": False,
        "backlog": 4096,
    }
    return uvicorn.Config(app, **(options | overrides))
