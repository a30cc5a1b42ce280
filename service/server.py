"""The HTTP server: uvicorn with the h11 parser, a deadline for request heads, a connection cap that
evicts idle connections, and a shutdown bounded by ``shutdown_grace_s``.

uvicorn alone keeps a connection that sent part of a request head forever and
(with httptools) accepts heads of any size, so a few thousand silent sockets
can exhaust the process's file descriptors.  :class:`GuardedH11` closes a
connection whose request head is not complete within ``header_timeout_s``
and, when ``max_connections`` are open, closes the oldest connection still
waiting for its head to make room, so a well-formed request (a health check)
always gets in.  h11 refuses heads over ``max_header_bytes`` (400); the header
count is checked by :mod:`service.middleware` (431).  This bounds the damage;
a deployment still belongs behind a reverse proxy (see docs/operations.md).
"""

from __future__ import annotations

import asyncio
import logging
import resource
import time
from collections import OrderedDict
from typing import Any

import h11
import uvicorn
from fastapi import FastAPI
from uvicorn.protocols.http.h11_impl import H11Protocol

from .settings import Settings

__all__ = ["GuardedH11", "Server", "config"]

log = logging.getLogger("reachavoid.server")

_SPARE_FDS = 256   # file descriptors kept for the database, the pool's pipes and logs


class GuardedH11(H11Protocol):
    """uvicorn's h11 protocol with a request-head deadline and eviction at the connection cap."""

    header_timeout_s = 10.0
    max_connections = 2048

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._head_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._waiting = _WAITING.setdefault(id(self.connections), OrderedDict())
        if len(self.connections) > self.max_connections:
            self._evict()
        self._watch_head()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._watch_head()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._cancel_head_timer()      # an idle keep-alive connection is uvicorn's keep-alive timeout's job

    @property
    def waiting_for_head(self) -> bool:
        return self.conn.their_state is h11.IDLE and not self.transport.is_closing()

    def _watch_head(self) -> None:
        """Arm the deadline while a request head is incomplete (data came, or the connection is new)."""
        if self.waiting_for_head and (self.cycle is None or self.cycle.response_complete):
            if self._head_timer is None:
                self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_overdue)
                self._waiting[id(self)] = self
        else:
            self._cancel_head_timer()

    def _cancel_head_timer(self) -> None:
        timer = getattr(self, "_head_timer", None)
        if timer is not None:
            timer.cancel()
            self._head_timer = None
            self._waiting.pop(id(self), None)

    def _head_overdue(self) -> None:
        self._head_timer = None
        self._waiting.pop(id(self), None)
        if self.waiting_for_head:
            self.transport.close()

    def _evict(self) -> None:
        """Close the oldest connection that is still waiting for a request head (never this one)."""
        while self._waiting:
            _, oldest = self._waiting.popitem(last=False)
            if oldest._head_timer is not None:
                oldest._head_timer.cancel()
                oldest._head_timer = None
            if oldest.waiting_for_head:
                oldest.transport.close()
                return


_WAITING: dict[int, OrderedDict[int, GuardedH11]] = {}
"""Per server (its connection set), the connections waiting for a request head, oldest first."""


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
    protocol = type("GuardedH11", (GuardedH11,), {"header_timeout_s": settings.header_timeout_s,
                                                  "max_connections": cap})
    options: dict[str, Any] = {
        "host": settings.host, "port": settings.port, "http": protocol, "ws": "none",
        "h11_max_incomplete_event_size": settings.max_header_bytes,
        "timeout_graceful_shutdown": settings.shutdown_grace_s, "timeout_keep_alive": 5,
        "log_config": None, "access_log": False, "log_level": settings.log_level, "server_header": False,
        "backlog": 4096,
    }
    return uvicorn.Config(app, **(options | overrides))
