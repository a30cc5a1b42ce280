"""``/v1/jobs``: submit long computations, poll them, cancel them."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from ..deps import ComputeDep, JobsDep, OffloadDep
from ..errors import ERROR_RESPONSES, ApiError
from ..jobs import JobManager, iso
from ..models import ErrorResponse, Job, JobCreated, JobRequest
from ..offload import JSONBodyRoute

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=JSONBodyRoute)

_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    401: ERROR_RESPONSES[401], 404: {"model": ErrorResponse, "description": "No job with this id (the message "
                                                                      "says when one was evicted)."}}


def _job_response(jobs: JobManager, job_id: str, cancel: bool) -> Response:
    """The job as JSON (its stored result decompressed: run it off the loop)."""
    if len(job_id) > 64:          # ids are 32 hex digits: not looked up, not echoed
        raise ApiError(404, "not_found", f"no job with this id ({len(job_id)} characters; job ids have 32)")
    if cancel:
        jobs.cancel(job_id)
    body = jobs.render(job_id)
    if body is None:
        evicted = jobs.evicted_at(job_id)
        if evicted is not None:
            raise ApiError(404, "not_found", f"job {job_id!r} was evicted at {iso(evicted)} (finished jobs are "
                           "kept job_retention_s, at most max_jobs of them)")
        raise ApiError(404, "not_found", f"no job with id {job_id!r}")
    return Response(body, media_type="application/json")


@router.post("", status_code=202, response_model=JobCreated, responses=ERROR_RESPONSES, operation_id="create_job",
             summary="Submit a job",
             description="The same body as `POST /v1/underapprox`, or as `POST /v1/reach_sets` with "
                         '`"kind": "reach_set"`; answers at once with the job id (and its URL in `Location`). '
                         "Poll `GET /v1/jobs/{id}` for the result.")
async def create_job(body: JobRequest, compute: ComputeDep, jobs: JobsDep, offload: OffloadDep,
                     response: Response) -> dict[str, Any]:
    job_id = await offload.run(lambda: jobs.submit(compute.prepare(body)))
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    return {"id": job_id, "status": "queued"}


@router.get("/{job_id}", response_model=Job, responses=_NOT_FOUND, operation_id="get_job", summary="Get a job",
            description="Status, progress (fraction of the initial states, or of a reach set's rays, done), "
                        "and the result or the error.")
async def get_job(job_id: str, jobs: JobsDep, offload: OffloadDep) -> Response:
    return await offload.run(_job_response, jobs, job_id, False)


@router.delete("/{job_id}", response_model=Job, responses=_NOT_FOUND, operation_id="cancel_job",
               summary="Cancel a job",
               description="Cancels a queued or running job (a running one has its worker process stopped) "
                           "and returns it; a finished job is returned unchanged.")
async def cancel_job(job_id: str, jobs: JobsDep, offload: OffloadDep) -> Response:
    return await offload.run(_job_response, jobs, job_id, True)
