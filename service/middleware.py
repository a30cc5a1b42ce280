"""The outermost layer of every request (pure ASGI, cheap): request id, the client's identity (its
API key, checked here, or its remote address) and rate limit, the body size limit, metrics, the
access log, and the catch-all that turns an unexpected exception into a bare 500."""

from __future__ import annotations

import logging
import time

from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import error_response
from .keys import KeyLimits, TooMany
from .logs import client, new_request_id, request_id
from .metrics import Metrics

__all__ = ["BodyTooLarge", "RequestContext", "is_protected"]

log = logging.getLogger("reachavoid.http")

_QUIET = ("/healthz", "/readyz", "/metrics")
_REJECTED = {401: "unauthorized", 413: "too_large", 422: "invalid", 429: "client_limit", 503: "overloaded"}


class BodyTooLarge(HTTPException):
    """Raised while the body is read (FastAPI passes HTTPExceptions on to the 413 handler)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body is over the limit of {limit} bytes (max_body_bytes)")


def _content_length(headers: dict[bytes, bytes]) -> int:
    value = headers.get(b"content-length", b"")
    return int(value) if value.isdigit() else 0


def is_protected(path: str) -> bool:
    """Paths that need an API key when keys are configured (the computing and job endpoints)."""
    return path.startswith("/v1/") or path == "/underapprox"


class RequestContext:
    """Request id (``X-Request-ID``: the client's if sane, else generated) on the response and in logs."""

    def __init__(self, app: ASGIApp, metrics: Metrics, limits: KeyLimits, max_body_bytes: int,
                 max_headers: int = 100) -> None:
        self.app = app
        self.max_headers = max_headers
        self.metrics = metrics
        self.limits = limits
        self.keyring = limits.keyring
        self.max_body = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        rid = new_request_id(headers.get(b"x-request-id", b"").decode("latin-1"))
        ctx = request_id.set(rid)
        if self.keyring:
            key = self.keyring.identify(headers[b"authorization"]) if b"authorization" in headers else None
            name = None if key is None else key.name
        else:
            name = scope["client"][0] if scope.get("client") else "unknown"
        who = client.set(name)
        t0 = time.perf_counter()
        state = {"status": 500, "started": False}

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                state["status"] = message["status"]
                state["started"] = True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode())]
            await send(message)

        received = 0

        async def receive_limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body:
                    raise BodyTooLarge(self.max_body)
            return message

        if len(scope["path"]) > 1 and scope["path"].endswith("/"):
            # one route per path, no redirect (Starlette's would build its Location from the Host header)
            scope = {**scope, "path": scope["path"].rstrip("/") or "/"}
        path = scope["path"]
        try:
            if len(scope["headers"]) > self.max_headers:
                await error_response(431, "headers_too_large", f"more than {self.max_headers} request headers "
                                     "(max_headers)")(scope, receive, send_with_id)
            elif sum(header == b"authorization" for header, _ in scope["headers"]) > 1:
                await error_response(400, "bad_request", "more than one Authorization header"
                                     )(scope, receive, send_with_id)
            elif self.keyring and name is None and is_protected(path):
                response = error_response(401, "unauthorized", "a valid bearer token is required "
                                          "(Authorization: Bearer <token>)", headers={"WWW-Authenticate": "Bearer"})
                await response(scope, receive, send_with_id)
            elif is_protected(path) and (limited := self._limited(name or "unknown")) is not None:
                await error_response(429, "rate_limited", f"{limited}; retry later",
                                     headers={"Retry-After": str(limited.retry_after)})(scope, receive, send_with_id)
            elif _content_length(headers) > self.max_body:
                await error_response(413, "payload_too_large", BodyTooLarge(self.max_body).detail
                                     )(scope, receive, send_with_id)
            else:
                await self.app(scope, receive_limited, send_with_id)
        except ClientDisconnect:      # the client left (or the server closed a stalled body): no one to answer
            state["status"] = 499
        except Exception:
            log.exception("unhandled error")
            if not state["started"]:
                response = error_response(500, "internal_error",
                                          f"internal error; the server log has details under request id {rid}")
                await response(scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - t0
            status = int(state["status"])
            route = scope.get("route")
            label = getattr(route, "path", "unmatched")
            self.metrics.request_seconds.labels(scope["method"], label, str(status)).observe(elapsed)
            if status in _REJECTED and path != "/readyz":
                self.metrics.rejections.labels(_REJECTED[status]).inc()
            if name is not None and is_protected(path):
                self.metrics.key_requests.labels(self.metrics.client_label(name), str(status)).inc()
            log.log(logging.DEBUG if path in _QUIET else logging.INFO, "%s %s %d", scope["method"], path, status,
                    extra={"method": scope["method"], "path": path, "status": status, "key": name,
                           "duration_ms": round(elapsed * 1000, 3)})
            client.reset(who)
            request_id.reset(ctx)

    def _limited(self, name: str) -> TooMany | None:
        """The client's request-rate limit, when this request is over it."""
        try:
            self.limits.request(name)
        except TooMany as exc:
            return exc
        return None
