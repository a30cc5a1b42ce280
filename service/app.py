"""The application factory: ``create_app(settings) -> FastAPI``, with the pool and job store in its lifespan."""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from importlib.metadata import version

from fastapi import Depends, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from starlette.concurrency import run_in_threadpool

from worker import tasks
from worker.execution import Executor, PoolExecutor

from .compute import Compute
from .deps import bearer
from .errors import install_handlers
from .jobs import JobManager, JobStore
from .keys import KeyLimits, Keyring
from .metrics import Metrics
from .middleware import RequestContext
from .offload import Offload
from .routes import docs, health, jobs, playground, reach_sets, systems, trajectories, underapprox
from .scheduler import BULK, INTERACTIVE, Scheduler
from .server import freeze_heap
from .settings import Settings
from .systems import SystemStore

__all__ = ["create_app"]

log = logging.getLogger("reachavoid.app")

DESCRIPTION = """Certified lower bounds on terminal-time stochastic reach-avoid probabilities
for discrete-time linear systems with Gaussian disturbances (FTBU), Boole's analytic bound, and
grid dynamic programming, for motion planners and verification pipelines.

Errors share one shape (`code`, `message`, `request_id`, and `detail` naming each field for 422).
Every response carries `X-Request-ID`. Limits (sizes, horizon, batch, DP grid, body size) are
server settings; see the README's configuration table."""


def lanes(settings: Settings, executor: Executor | None = None) -> Scheduler:
    """The scheduler and its lanes: ``executor`` for both when given; a Dask cluster for both when
    ``settings.scheduler`` is set (its queue ordered by the tasks' priorities); else two local pools,
    the interactive one and the bulk one at ``nice`` 10 (docs/operations.md)."""
    capacity = settings.workers + settings.queue_size
    if executor is None and settings.scheduler:
        from worker.execution.dask_cluster import DaskExecutor

        executor = DaskExecutor(settings.scheduler, settings.queue_size, stop_grace_s=settings.timeout_grace_s)
    if executor is not None:
        return Scheduler({INTERACTIVE: (executor, executor.workers), BULK: (executor, executor.workers)}, capacity,
                         settings.anticipate_s)
    interactive = settings.interactive_workers or settings.workers

    def pool(workers: int, nice: int) -> PoolExecutor:
        return PoolExecutor(workers, workers, settings.mp_context, initializer=tasks.initialize,
                            preload=tasks.ENGINE_MODULES, nice=nice, stop_grace_s=settings.timeout_grace_s)
    return Scheduler({INTERACTIVE: (pool(interactive, 0), interactive), BULK: (pool(settings.workers, 10),
                                                                               settings.workers)}, capacity,
                     settings.anticipate_s)


def create_app(settings: Settings | None = None, executor: Executor | None = None) -> FastAPI:
    """The service.  ``executor`` (both lanes) defaults to the lanes built from ``settings``
    (:func:`lanes`)."""
    settings = settings or Settings()
    pool = lanes(settings, executor)
    metrics = Metrics(pool.in_flight, lambda: pool.capacity)
    limits = KeyLimits(Keyring(settings.keys()), settings.key_max_in_flight, settings.key_rate)
    metrics.watch(pool.lanes, limits.in_flight)
    compute = Compute(settings, pool, metrics, limits)
    offload = Offload(settings.request_threads, settings.inline_body_bytes)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = JobStore(settings.jobs_path)
        compute.systems = SystemStore(settings.jobs_path)
        stale = store.interrupt_unfinished("the service restarted before the job finished")
        if stale:
            log.warning("marked %d jobs of a previous run interrupted", stale)
        await run_in_threadpool(pool.start)
        manager = JobManager(store, compute)
        app.state.jobs = manager

        def stop_work() -> None:
            """The grace is over: running jobs end interrupted, waiting requests answer 503."""
            manager.begin_shutdown()
            pool.cancel_all()
        app.state.stop_work = stop_work
        freeze_heap()
        log.info("ready", extra={"workers": pool.workers, "capacity": pool.capacity,
                                 "data_dir": str(settings.data_dir)})
        try:
            yield
        finally:
            manager.begin_shutdown()
            # the server already waited for open requests since the signal: running jobs get what is left
            asked = getattr(app.state, "shutdown_asked", None)
            spent = 0.0 if asked is None else time.monotonic() - asked
            await run_in_threadpool(pool.shutdown, max(0.0, settings.shutdown_grace_s - spent))
            manager.finish_shutdown()
            store.close()
            compute.systems.close()
            offload.shutdown()
            app.state.jobs = app.state.stop_work = None

    app = FastAPI(title="Reach-avoid verification service", version=version("reachavoid"),
                  description=DESCRIPTION, lifespan=lifespan, docs_url=None, redoc_url=None,
                  redirect_slashes=False)
    app.state.settings = settings
    app.state.compute = compute
    app.state.metrics = metrics
    app.state.jobs = app.state.stop_work = None
    app.state.offload = offload
    install_handlers(app)
    # the OpenAPI declares bearer auth only when it is on; a declaration only (the middleware checks the key),
    # which the routes' direct call of their endpoint does not run (service.offload._direct_call)
    auth = [Depends(bearer)] if limits.keyring else []
    for module in (underapprox, reach_sets, trajectories, jobs, systems):
        app.include_router(module.router, dependencies=auth)
    app.include_router(health.router)
    docs.install(app)
    playground.install(app)
    app.add_middleware(RequestContext, metrics=metrics, limits=limits, max_body_bytes=settings.max_body_bytes,
                       max_headers=settings.max_headers)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "Content-Type", "X-Request-ID"],
                           expose_headers=["X-Request-ID", "Location", "Retry-After"])
    return app
