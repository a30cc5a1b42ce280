"""``/playground``: one page that draws a problem and runs it against this service's own API.

The page and its script and style are files of this package (:data:`STATIC`), served under
:data:`ASSETS`: no CDN, so it works offline.
``/playground/examples`` gives the reference problems as request bodies, built once by a worker
(:func:`worker.tasks.playground.examples`) and kept.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import HTMLResponse, Response
from fastapi.staticfiles import StaticFiles

from worker.execution import QueueFull
from worker.tasks import playground

from ..deps import ComputeDep
from ..errors import ApiError

__all__ = ["ASSETS", "STATIC", "install"]

ASSETS = "/static/playground"
STATIC = Path(__file__).resolve().parents[1] / "static" / "playground"
_EXAMPLES_TIMEOUT_S = 60.0
router = APIRouter(include_in_schema=False)


@router.get("/playground")
async def page() -> HTMLResponse:
    return HTMLResponse((STATIC / "index.html").read_text())


@router.get("/playground/examples")
async def examples(request: Request, compute: ComputeDep) -> Response:
    """``{"examples": {name: POST /v1/underapprox body}}`` (double_integrator, cwh, chain)."""
    body: bytes | None = getattr(request.app.state, "playground_examples", None)
    if body is None:
        try:
            task = compute.executor.submit(playground.examples, None, timeout=_EXAMPLES_TIMEOUT_S)
        except QueueFull:
            raise ApiError(503, "queue_full", "the queue is full; retry later",
                           headers={"Retry-After": str(compute.settings.retry_after_s)}) from None
        try:
            raw = await asyncio.wrap_future(task.future)
        except Exception as exc:
            raise compute.failure(exc) from None
        body = request.app.state.playground_examples = json.dumps(raw).encode()
    return Response(body, media_type="application/json")


def install(app: FastAPI) -> None:
    """Serve ``/playground``, its examples and its assets."""
    app.mount(ASSETS, StaticFiles(directory=STATIC), name="playground")
    app.include_router(router)
