"""``POST /v1/underapprox`` (and its alias ``POST /underapprox``): compute now, answer in the response."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from worker.tasks.payloads import Query, Reach, Trajectories

from ..compute import Compute
from ..deps import ComputeDep, OffloadDep
from ..errors import ERROR_RESPONSES
from ..models import ErrorResponse, UnderapproxRequest, UnderapproxResponse
from ..offload import JSONBodyRoute, Offload, json_response

router = APIRouter(tags=["underapprox"], route_class=JSONBodyRoute)

_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    500: {"model": ErrorResponse, "description": "The worker process died or the computation failed."},
    504: {"model": ErrorResponse, "description": "No result within the time limit plus the grace period."},
}

_DESCRIPTION = """Certified lower bounds on the reach-avoid probability for one initial state or a batch.

A deadline (`options.time_limit_s`) that passes returns the best certified bound found so far with
status `time_limit`; a computation still running `timeout_grace_s` after it is stopped (504)."""


async def _solve_now(body: UnderapproxRequest, compute: Compute, offload: Offload, request: Request) -> Response:
    """Validate, compute and wait (cancelled if the client leaves), serialize: the first and last on the
    loop for a small body, else in a thread."""
    size = request.state.body_size
    payload = await offload.run_for(size, compute.prepare, body)
    result = await compute.run(payload, lambda: disconnected(request))
    return await offload.run_for(answer_size(size, payload), json_response, result)


def answer_size(body_size: int, payload: Query | Reach | Trajectories) -> int:
    """What rendering the answer costs, in body-size terms: as the body, unless a DP value function
    (up to max_result_mb) comes back."""
    return 1 << 62 if payload.options.get("return_value_function") else body_size


async def disconnected(request: Request) -> None:
    """Returns when the client has closed its connection (the body is already read)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


@router.post("/v1/underapprox", response_model=UnderapproxResponse, responses=_RESPONSES,
             operation_id="underapprox", summary="Solve now", description=_DESCRIPTION)
async def underapprox(body: UnderapproxRequest, compute: ComputeDep, offload: OffloadDep, request: Request
                      ) -> Response:
    return await _solve_now(body, compute, offload, request)


@router.post("/underapprox", response_model=UnderapproxResponse, responses=_RESPONSES,
             operation_id="underapprox_alias", summary="Solve now (alias)",
             description="The same as `POST /v1/underapprox`, under the path planners were given.")
async def underapprox_alias(body: UnderapproxRequest, compute: ComputeDep, offload: OffloadDep, request: Request
                            ) -> Response:
    return await _solve_now(body, compute, offload, request)
