"""``/v1/systems``: register a system once, then refer to it by id in requests."""

from __future__ import annotations

from fastapi import APIRouter, Response

from ..deps import ComputeDep, OffloadDep, SystemsDep
from ..errors import ERROR_RESPONSES, ApiError
from ..models import ErrorResponse, RegisteredSystem, SystemSpec
from ..offload import JSONBodyRoute, json_response
from ..systems import SystemStore
from ..validation import check_system

router = APIRouter(prefix="/v1/systems", tags=["systems"], route_class=JSONBodyRoute)


def shown(system_id: str) -> str:
    """The id as a message shows it: quoted, or only its length when it cannot be an id (ids have 28)."""
    return repr(system_id) if len(system_id) <= 64 else f"with this id ({len(system_id)} characters; ids have 28)"


@router.post("", status_code=201, response_model=RegisteredSystem, responses=ERROR_RESPONSES,
             operation_id="register_system", summary="Register a system",
             description="Stores the system (the `system` object of a request) and returns its id, a content "
                         "hash: registering the same system again gives the same id. Requests may then give "
                         '`"system": "<id>"`.')
async def register_system(body: SystemSpec, compute: ComputeDep, systems: SystemsDep, offload: OffloadDep
                          ) -> Response:
    def register() -> Response:
        check_system(body, compute.settings)
        lim = compute.settings
        system_id = systems.put(body, lim.system_retention_s, lim.max_systems)
        if system_id is None:
            raise ApiError(507, "systems_full", f"{lim.max_systems} systems are registered (max_systems); "
                           "delete some with DELETE /v1/systems/{id}")
        return json_response({"id": system_id, "system": body.model_dump(mode="json")}, 201,
                             {"Location": f"/v1/systems/{system_id}"})
    return await offload.run(register)


@router.get("/{system_id}", response_model=RegisteredSystem, operation_id="get_system", summary="Get a system",
            responses={401: ERROR_RESPONSES[401],
                       404: {"model": ErrorResponse, "description": "No system with this id."}})
async def get_system(system_id: str, systems: SystemsDep, offload: OffloadDep) -> Response:
    return await offload.run(_system_response, systems, system_id)


def _system_response(systems: SystemStore, system_id: str) -> Response:
    spec = systems.get(system_id) if len(system_id) <= 64 else None
    if spec is None:
        raise ApiError(404, "not_found", f"no registered system {shown(system_id)}")
    return json_response({"id": system_id, "system": spec.model_dump(mode="json")})


@router.delete("/{system_id}", status_code=204, operation_id="delete_system", summary="Delete a system",
               responses={401: ERROR_RESPONSES[401],
                          404: {"model": ErrorResponse, "description": "No system with this id."}})
async def delete_system(system_id: str, systems: SystemsDep, offload: OffloadDep) -> Response:
    if len(system_id) > 64 or not await offload.run(systems.delete, system_id):
        raise ApiError(404, "not_found", f"no registered system {shown(system_id)}")
    return Response(status_code=204)
