"""Between the routes and the executor: validate, submit, and turn outcomes into responses or errors."""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Awaitable, Callable
from concurrent.futures import CancelledError
from typing import Any, overload

from worker.engine.methods import get
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.problem import TimeLimitExceeded
from worker.execution import OnProgress, OnStart, QueueFull, Task, TaskTimeout, WorkerDied
from worker.tasks import playground, query
from worker.tasks.payloads import Answer, Query, Reach, ReachAnswer, Trajectories, TrajectoriesAnswer

from . import fanout
from .errors import ApiError
from .keys import KeyLimits, TooMany
from .logs import client, random_id
from .metrics import Metrics
from .models import ReachSetRequest, TrajectoriesRequest, UnderapproxRequest
from .scheduler import BULK, INTERACTIVE, Calibration, Scheduler
from .settings import Settings
from .systems import SystemStore
from .validation import InvalidRequest, prepare, prepare_reach, prepare_trajectories

__all__ = ["Compute"]

log = logging.getLogger("reachavoid.compute")

STOP_ALLOWANCE_S = 0.25
"""The engine's task deadline: the payload's ``seconds`` plus this (the methods answer at their own limit;
it stops loops that have none)."""


class Compute:
    """The service's use of the :class:`~service.scheduler.Scheduler` (shared by the sync route and jobs)."""

    def __init__(self, settings: Settings, executor: Scheduler, metrics: Metrics, limits: KeyLimits) -> None:
        self.settings = settings
        self.executor = executor
        self.metrics = metrics
        self.limits = limits
        self.calibration = Calibration()
        self.systems: SystemStore | None = None     # set by the app's lifespan

    @overload
    def prepare(self, req: ReachSetRequest) -> Reach: ...
    @overload
    def prepare(self, req: TrajectoriesRequest) -> Trajectories: ...
    @overload
    def prepare(self, req: UnderapproxRequest) -> Query: ...

    def prepare(self, req: UnderapproxRequest | ReachSetRequest | TrajectoriesRequest) -> Query | Reach | Trajectories:
        """The worker payload (a registered system resolved), or :class:`InvalidRequest` (422)."""
        if isinstance(req.system, str):
            spec = self.systems.get(req.system) if self.systems is not None else None
            if spec is None:
                raise InvalidRequest([{"loc": ("system",), "type": "not_found",
                                       "msg": f"system: no registered system {req.system!r} (POST /v1/systems)"}])
            req = req.model_copy(update={"system": spec})
        if isinstance(req, ReachSetRequest):
            return prepare_reach(req, self.settings)
        if isinstance(req, TrajectoriesRequest):
            return prepare_trajectories(req, self.settings)
        return prepare(req, self.settings)

    def lane(self, payload: Query | Reach | Trajectories) -> str:
        """The lane of a computation: its predicted seconds (the method's model, scaled by what the workers
        measured for its kind) against ``interactive_max_s``."""
        predicted = getattr(payload, "cost_s", payload.seconds) * self.calibration.scale(_kind(payload))
        return INTERACTIVE if predicted < self.settings.interactive_max_s else BULK

    def submit(self, payload: Query | Reach | Trajectories, *, task_id: str | None = None,
               on_start: OnStart | None = None, on_progress: OnProgress | None = None) -> tuple[Task, float]:
        """Queue the computation in its lane for the current client, with the engine's deadline (its
        ``seconds`` + :data:`STOP_ALLOWANCE_S`) and the hard timeout (its ``seconds`` + grace);
        ``(task, submitted_at)``.

        :class:`ApiError` 429 past the client's limit of computations in flight, 503 when the queue is full.
        """
        who = client.get() or "unknown"
        route = fanout.Route(self.settings.timeout_grace_s, STOP_ALLOWANCE_S, self.lane(payload), who)
        task_id = task_id or random_id()
        try:
            self.limits.enter(who)
        except TooMany as exc:
            raise ApiError(429, "too_many_in_flight", f"{exc}; retry later",
                           headers={"Retry-After": str(exc.retry_after)}) from None
        try:
            if isinstance(payload, Reach):          # anchor, rays on every worker, hull
                task: Task = fanout.reach_set(self.executor, route, payload, task_id, on_start, on_progress)
            elif isinstance(payload, Trajectories):
                task = self.executor.submit(playground.trajectories, payload, task_id=task_id, on_start=on_start,
                                            on_progress=on_progress, **route.limits(payload.seconds))
            elif payload.many and len(payload.x0) >= fanout.SPLIT_MIN and self.executor.workers > 1 \
                    and get(payload.method).splittable and payload.input_sequences is None:   # one part per worker
                task = fanout.split_batch(self.executor, route, payload, task_id, on_start, on_progress)
            else:
                task = self.executor.submit(query.solve_query, payload, task_id=task_id, on_start=on_start,
                                            on_progress=on_progress, **route.limits(payload.seconds))
        except QueueFull as exc:
            self.limits.leave(who)
            raise ApiError(503, "queue_full", f"{exc}; retry later",
                           headers={"Retry-After": str(self.settings.retry_after_s)}) from None
        except RuntimeError:
            self.limits.leave(who)
            raise ApiError(503, "unavailable", "the service is shutting down",
                           headers={"Retry-After": str(self.settings.retry_after_s)}) from None
        submitted = time.time()
        label = self.metrics.client_label(who)
        self.metrics.key_computations.labels(label, route.lane).inc()
        task.future.add_done_callback(lambda f: self._ended(f, payload, who, label, submitted))
        return task, submitted

    def _ended(self, future: Any, payload: Query | Reach | Trajectories, who: str, label: str,
               submitted: float) -> None:
        """A computation ended: the client's count, its seconds, and the measured time for the lanes' model."""
        self.limits.leave(who)
        self.metrics.key_compute_seconds.labels(label).inc(max(0.0, time.time() - submitted))
        if future.cancelled() or future.exception() is not None or isinstance(payload, Trajectories):
            return
        timing = future.result().body["timing"]
        measured = timing.get("precompute_s", 0.0) + timing.get("solve_s", 0.0) if "solve_s" in timing \
            else timing.get("anchor_s", 0.0) + timing.get("rays_s", 0.0) + timing.get("hull_s", 0.0)
        self.calibration.observe(_kind(payload), payload.cost_s, measured)

    def finish(self, raw: Answer | ReachAnswer | TrajectoriesAnswer, submitted_at: float) -> dict[str, Any]:
        """The response body: the worker's, with ``queue_s`` and ``total_s`` measured from submission.

        Only a query looks up the per-problem cache, so only an :class:`Answer` counts a hit or a miss."""
        response = raw.body
        timing = response["timing"]
        timing["queue_s"] = max(0.0, raw.worker.started_at - submitted_at)
        timing["total_s"] = max(0.0, time.time() - submitted_at)
        if isinstance(raw, Answer):
            self.metrics.observe_result(response["method"], timing["precompute_s"] + timing["solve_s"],
                                        timing["queue_s"], raw.cache_hit)
        elif isinstance(raw, ReachAnswer):
            self.metrics.observe_result(f"reach_set_{response['method']}", timing["total_s"], timing["queue_s"])
        else:
            self.metrics.observe_result("trajectories", timing["total_s"], timing["queue_s"])
        return response

    def failure(self, exc: BaseException) -> ApiError | InvalidRequest:
        """The error for a computation that did not return.

        Only the engine's :class:`InvalidProblem` is the client's mistake (a 422); any other
        exception raised by the computation is a 500 ``compute_error``, logged with its traceback.
        """
        if isinstance(exc, InvalidProblem):
            return InvalidRequest.from_problem(exc)
        if isinstance(exc, TaskTimeout | TimeLimitExceeded):
            self.metrics.failures.labels("timeout").inc()
            return ApiError(504, "timeout", f"no result: {exc}")
        if isinstance(exc, QueueFull):
            return ApiError(503, "queue_full", f"{exc}; retry later",
                            headers={"Retry-After": str(self.settings.retry_after_s)})
        if isinstance(exc, WorkerDied):
            self.metrics.failures.labels("worker_died").inc()
            return ApiError(500, "worker_died", str(exc))
        if isinstance(exc, CancelledError):
            return ApiError(503, "cancelled", "the computation was cancelled (the service is shutting down)")
        self.metrics.failures.labels("error").inc()
        log.error("computation failed: %r%s", exc, _remote_traceback(exc),
                  exc_info=(type(exc), exc, exc.__traceback__))
        return ApiError(500, "compute_error", f"the computation failed ({type(exc).__name__}); the server log "
                        "has details")

    async def run(self, payload: Query | Reach | Trajectories,
                  disconnected: Callable[[], Awaitable[Any]] | None = None) -> dict[str, Any]:
        """Compute now and wait: the response body, or an :class:`ApiError` / :class:`InvalidRequest`.

        The computation is cancelled (its worker stopped) when ``disconnected()`` returns (the
        client went away), when it is still queued ``max_queue_wait_s`` after submission (503),
        or when this coroutine is cancelled (the server stops).
        """
        started = threading.Event()
        task, submitted = self.submit(payload, on_start=lambda _pid: started.set())
        result = asyncio.ensure_future(asyncio.wrap_future(task.future))
        watch = asyncio.ensure_future(disconnected()) if disconnected is not None else None
        waits = {result} | ({watch} if watch is not None else set())
        deadline = time.monotonic() + self.settings.max_queue_wait_s
        try:
            while not result.done():
                timeout = None if started.is_set() else max(deadline - time.monotonic(), 0.0)
                done, _ = await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
                if result in done:
                    break
                if watch is not None and watch in done:
                    task.cancel()
                    self.metrics.failures.labels("client_gone").inc()
                    raise ApiError(499, "client_closed", "the client closed the connection; the computation "
                                   "was cancelled")
                if not started.is_set() and time.monotonic() >= deadline:
                    task.cancel()
                    self.metrics.failures.labels("queue_wait").inc()
                    raise ApiError(503, "queue_wait", f"no worker became free within max_queue_wait_s = "
                                   f"{self.settings.max_queue_wait_s:g} s; retry later",
                                   headers={"Retry-After": str(self.settings.retry_after_s)})
        except asyncio.CancelledError:
            task.cancel()          # the server is stopping this request: stop its computation too
            current = asyncio.current_task()
            if task.future.cancelled() and current is not None and not current.cancelling():
                raise self.failure(CancelledError()) from None
            raise
        finally:
            if watch is not None:
                watch.cancel()
        try:
            raw = result.result()
        except (CancelledError, asyncio.CancelledError):
            raise self.failure(CancelledError()) from None
        except Exception as exc:
            raise self.failure(exc) from None
        return self.finish(raw, submitted)


def _kind(payload: Query | Reach | Trajectories) -> str:
    """What the lanes' calibration tells apart: the method (reach sets by theirs) and the order of magnitude
    of the prediction (a 10 ms query and a 10 s one of the same method err differently)."""
    what = "trajectories" if isinstance(payload, Trajectories) else \
        f"reach_set_{payload.method}" if isinstance(payload, Reach) else payload.method
    predicted = getattr(payload, "cost_s", payload.seconds)
    return f"{what}:1e{round(math.log10(max(predicted, 1e-4)))}"


def _remote_traceback(exc: BaseException) -> str:
    """The worker-side traceback the local pool attaches to an exception it sends back (``traceback``)."""
    remote = getattr(exc, "traceback", None)
    return f"\nworker traceback:\n{remote}" if isinstance(remote, str) and remote else ""
