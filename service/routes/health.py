"""``/healthz`` (the process answers), ``/readyz`` (it can take work), ``/metrics`` (Prometheus)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from ..deps import ComputeDep, MetricsDep
from ..models import Health, Ready

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, operation_id="healthz", summary="Liveness")
async def healthz() -> dict[str, Any]:
    return {"status": "ok"}


@router.get("/readyz", response_model=Ready, operation_id="readyz", summary="Readiness",
            responses={503: {"model": Ready, "description": "Not ready: the worker pool is not running, its queue is "
                                                      "full, or the service is stopping."}},
            description="`store` is `degraded` while writes to the job store fail (a full disk): synchronous "
                        "requests still work, job outcomes that cannot be written end `failed`.")
async def readyz(request: Request, compute: ComputeDep) -> Any:
    ex = compute.executor
    in_flight = ex.in_flight()
    jobs = getattr(request.app.state, "jobs", None)
    ready = (ex.ready() and jobs is not None
             and getattr(request.app.state, "shutdown_asked", None) is None and in_flight < ex.capacity)
    body = {"status": "ready" if ready else "not_ready", "workers": getattr(ex, "workers", 0),
            "in_flight": in_flight, "capacity": ex.capacity,
            "store": "degraded" if jobs is not None and jobs.store_degraded else "ok"}
    return body if ready else JSONResponse(body, status_code=503)


@router.get("/metrics", operation_id="metrics", summary="Prometheus metrics",
            response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}},
                                                      "description": "The Prometheus text format."}})
async def metrics(m: MetricsDep) -> Response:
    return Response(m.render(), media_type=CONTENT_TYPE_LATEST)
