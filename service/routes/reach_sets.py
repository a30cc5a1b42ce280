"""``POST /v1/reach_sets``: a certified polytope of initial states, computed now (jobs: ``"kind": "reach_set"``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from ..deps import ComputeDep, OffloadDep
from ..errors import ERROR_RESPONSES
from ..models import ErrorResponse, ReachSetRequest, ReachSetResponse
from ..offload import JSONBodyRoute, json_response
from .underapprox import answer_size, disconnected

router = APIRouter(tags=["reach sets"], route_class=JSONBodyRoute)

_RESPONSES: dict[int | str, dict[str, Any]] = {
    **ERROR_RESPONSES,
    500: {"model": ErrorResponse, "description": "A worker process died or the computation failed."},
    504: {"model": ErrorResponse, "description": "No result within the time limit plus the grace period."},
}

_DESCRIPTION = """The initial states (within the slice `E x0 = f`) from which some open-loop plan succeeds with
probability at least `threshold`, as a certified inner polytope `H x <= g` within the slice.

The anchor maximizes the certified probability over the slice; along each of K directions a ray search finds
the last step whose bound stays >= threshold, and that vertex is certified on fresh points at confidence
1 - (1 - c)/K, so the whole hull holds at confidence c. Any point of the hull succeeds with the blend of the
vertices' plans (barycentric weights; `service.client.blend_plan`). The rays run on all workers. An empty set is
a 200 with status `empty`; at `options.time_limit_s` the hull of the vertices found so far is returned with
status `time_limit` (still certified)."""


@router.post("/v1/reach_sets", response_model=ReachSetResponse, responses=_RESPONSES, operation_id="reach_set",
             summary="Reach set now", description=_DESCRIPTION)
async def reach_set(body: ReachSetRequest, compute: ComputeDep, offload: OffloadDep, request: Request
                    ) -> Response:
    size = request.state.body_size
    payload = await offload.run_for(size, compute.prepare, body)
    result = await compute.run(payload, lambda: disconnected(request))
    return await offload.run_for(answer_size(size, payload), json_response, result)
