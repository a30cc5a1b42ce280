"""``POST /v1/trajectories``: sampled runs of a plan or an affine policy, marked safe or failed (for pictures)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from ..deps import ComputeDep, OffloadDep
from ..errors import ERROR_RESPONSES
from ..models import ErrorResponse, TrajectoriesRequest, TrajectoriesResponse
from ..offload import JSONBodyRoute, json_response
from .underapprox import disconnected

router = APIRouter(tags=["trajectories"], route_class=JSONBodyRoute)

_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    500: {"model": ErrorResponse, "description": "The worker process died or the simulation failed."},
}

_DESCRIPTION = """Simulates `samples` runs of an open-loop plan (`input_sequence`, e.g. a result's) or an affine
disturbance-feedback policy (`policy`, from method `affine`) from `x0`, drawing the disturbance with its own
sampler, and returns the states x_0..x_N of each (restricted to `coordinates`), whether it stayed in the tube, and
the nominal path (every disturbance at its mean). An illustration: the certified numbers come from
`POST /v1/underapprox`; `safe_fraction` is a plain Monte Carlo estimate of the same probability."""


@router.post("/v1/trajectories", response_model=TrajectoriesResponse, responses=_RESPONSES,
             operation_id="trajectories", summary="Sample trajectories", description=_DESCRIPTION)
async def trajectories(body: TrajectoriesRequest, compute: ComputeDep, offload: OffloadDep, request: Request
                       ) -> Response:
    payload = await offload.run(compute.prepare, body)
    return await offload.run(json_response, await compute.run(payload, lambda: disconnected(request)))
