"""service.middleware: request ids, the body-size limit, bearer auth and the last-resort 500, around a
small ASGI app of its own (so only the middleware is under test)."""

from __future__ import annotations

import re

import pytest
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import JSONResponse
from starlette.routing import Route
from starlette.testclient import TestClient

from service.keys import Key, KeyLimits, Keyring
from service.metrics import Metrics
from service.middleware import RequestContext

LIMIT = 1000


async def echo(request: Request) -> JSONResponse:
    body = await request.body()
    return JSONResponse({"bytes": len(body)})


async def boom(request: Request) -> JSONResponse:
    raise RuntimeError("secret internals")


def _client(token: str | None = None) -> tuple[TestClient, Metrics]:
    metrics = Metrics(lambda: 0.0, lambda: 1.0)
    limits = KeyLimits(Keyring([Key("default", token)] if token else []), 0, 0.0)
    app = Starlette(routes=[Route("/v1/echo", echo, methods=["POST"]), Route("/healthz", echo, methods=["POST"]),
                            Route("/v1/boom", boom, methods=["GET"])],
                    middleware=[Middleware(RequestContext, metrics=metrics, limits=limits, max_body_bytes=LIMIT)])
    return TestClient(app, raise_server_exceptions=False), metrics     # placed as the service places it


def _count(metrics: Metrics, reason: str) -> float:
    return metrics.registry.get_sample_value("reachavoid_rejections_total", {"reason": reason}) or 0.0


def test_request_ids_are_kept_when_sane_and_replaced_otherwise() -> None:
    client, _ = _client()
    kept = client.post("/v1/echo", content=b"{}", headers={"X-Request-ID": "planner-7.run:42"})
    assert kept.status_code == 200 and kept.headers["x-request-id"] == "planner-7.run:42"
    for bad in ("has space", "x" * 129, "semi;colon"):
        new = client.post("/v1/echo", content=b"{}", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert re.fullmatch(r"[0-9a-f]{32}", new), new
    a, b = (client.post("/v1/echo", content=b"{}").headers["x-request-id"] for _ in range(2))
    assert a != b


@pytest.mark.parametrize("chunked", [False, True])
def test_bodies_over_the_limit_are_413(chunked: bool) -> None:
    client, metrics = _client()
    assert client.post("/v1/echo", content=b"x" * LIMIT).json() == {"bytes": LIMIT}
    big = b"x" * (LIMIT + 1)
    content = iter([big[:600], big[600:]]) if chunked else big      # no Content-Length when streamed
    response = client.post("/v1/echo", content=content)
    assert response.status_code == 413
    assert _count(metrics, "too_large") == 1.0


def test_a_token_guards_the_api_paths_only() -> None:
    client, metrics = _client(token="s3cret")
    denied = client.post("/v1/echo", content=b"{}")
    assert denied.status_code == 401 and denied.headers["www-authenticate"] == "Bearer"
    assert denied.json()["code"] == "unauthorized" and denied.json()["request_id"] == denied.headers["x-request-id"]
    wrong = client.post("/v1/echo", content=b"{}", headers={"Authorization": "Bearer s3cre"})
    assert wrong.status_code == 401 and _count(metrics, "unauthorized") == 2.0
    assert client.post("/v1/echo", content=b"{}", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    assert client.post("/healthz", content=b"{}").status_code == 200        # health stays open


def test_an_unhandled_error_is_a_bare_500_with_the_request_id() -> None:
    client, _ = _client()
    response = client.get("/v1/boom", headers={"X-Request-ID": "trace-me"})
    assert response.status_code == 500
    body = response.json()
    assert body["code"] == "internal_error" and "trace-me" in body["message"]
    assert "secret internals" not in response.text and "Traceback" not in response.text
