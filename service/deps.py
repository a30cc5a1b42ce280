"""Dependencies of the routes, as ``Annotated`` aliases."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPBearer

from .compute import Compute
from .jobs import JobManager
from .metrics import Metrics
from .offload import Offload
from .systems import SystemStore

__all__ = ["ComputeDep", "JobsDep", "MetricsDep", "OffloadDep", "SystemsDep", "bearer"]

bearer = HTTPBearer(auto_error=False, description="Required when the service runs with a token "
                    "(`--token-file` or `REACHAVOID_TOKEN`); off by default.")
"""Declares bearer auth in the OpenAPI document; the check itself is in :mod:`service.middleware`."""


async def _compute(request: Request) -> Compute:
    compute: Compute = request.app.state.compute
    return compute


async def _jobs(request: Request) -> JobManager:
    jobs: JobManager = request.app.state.jobs
    return jobs


async def _metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def _offload(request: Request) -> Offload:
    offload: Offload = request.app.state.offload
    return offload


async def _systems(request: Request) -> SystemStore:
    systems: SystemStore | None = request.app.state.compute.systems
    assert systems is not None, "the lifespan opened the system store"
    return systems


ComputeDep = Annotated[Compute, Depends(_compute)]
JobsDep = Annotated[JobManager, Depends(_jobs)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
OffloadDep = Annotated[Offload, Depends(_offload)]
SystemsDep = Annotated[SystemStore, Depends(_systems)]
