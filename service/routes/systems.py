"""``/v1/systems``: register a system once, then refer to it by id in requests."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Response

from ..deps import ComputeDep, SystemsDep, bearer
from ..errors import ERROR_RESPONSES, ApiError
from ..models import ErrorResponse, RegisteredSystem, SystemSpec
from ..validation import check_system

router = APIRouter(prefix="/v1/systems", tags=["systems"], dependencies=[Depends(bearer)])


@router.post("", status_code=201, response_model=RegisteredSystem, responses=ERROR_RESPONSES,
             operation_id="register_system", summary="Register a system",
             description="Stores the system (the `system` object of a request) and returns its id, a content "
                         "hash: registering the same system again gives the same id. Requests may then give "
                         '`"system": "<id>"`.')
async def register_system(body: SystemSpec, compute: ComputeDep, systems: SystemsDep, response: Response
                          ) -> dict[str, Any]:
    check_system(body, compute.settings)
    system_id = systems.put(body)
    response.headers["Location"] = f"/v1/systems/{system_id}"
    return {"id": system_id, "system": body}


@router.get("/{system_id}", response_model=RegisteredSystem, operation_id="get_system", summary="Get a system",
            responses={401: ERROR_RESPONSES[401],
                       404: {"model": ErrorResponse, "description": "No system with this id."}})
async def get_system(system_id: str, systems: SystemsDep) -> dict[str, Any]:
    spec = systems.get(system_id)
    if spec is None:
        raise ApiError(404, "not_found", f"no registered system {system_id!r}")
    return {"id": system_id, "system": spec}
