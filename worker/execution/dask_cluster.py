"""The :class:`~worker.execution.base.Executor` protocol on a ``dask.distributed`` cluster.

:class:`DaskExecutor` connects a :class:`distributed.Client` to a running
scheduler (``dask scheduler`` + ``dask worker``s, or a ``LocalCluster``) and
maps Dask's outcomes onto the local pool's::

    result          what ``fn`` returned
    TaskTimeout     it ran longer than its timeout (enforced here, by a timer; see below)
    WorkerDied      its worker was lost more often than the scheduler allows (``KilledWorker``)
    CancelledError  it was cancelled
    any other       raised by ``fn`` itself

Differences from the local pool, all due to Dask:

- Dask cannot kill a running task.  On a timeout or a cancel the caller gets its
  answer at once and the running task is told to stop: a flag set in its worker
  process (``Client.run``), which is the engine's cancel flag
  (:mod:`worker.engine.support.stop`), so the task returns within a fraction of a
  second.  Its Dask future is kept until then, so that the scheduler still counts
  its worker busy and places new work elsewhere, and the task's worker counts as
  free (``Task.freed``) only once it returned: a cancelled reach set's parts no
  longer free slots that its next parts (cancelled a moment later) would fill.
  A task still running ``stop_grace_s`` later (a native call that never returns)
  is released and abandoned; a task that had not started is released at once.
- Lanes: the service submits interactive tasks with a higher Dask priority, so
  they run before queued bulk tasks as soon as a worker thread is free.
- A worker lost mid-task makes the scheduler run the task again elsewhere (up
  to ``distributed.scheduler.allowed-failures`` times, default 3); only then
  does the task fail with :class:`WorkerDied`.  The timeout restarts with each run.
- Start and progress events travel as Dask events (``Worker.log_event`` ->
  ``Client.subscribe_topic``), best effort like the pool's.

The engine's caches are module-level, so each Dask worker process keeps its own.
Needs the ``dask`` extra (``pip install .[dask]``).
"""

from __future__ import annotations

import logging
import os
import threading
import uuid
from collections.abc import Callable
from concurrent.futures import CancelledError, wait
from typing import Any

from distributed import Client, KilledWorker, get_worker

from ..engine.support import stop
from .base import START, OnProgress, OnStart, Reporter, Task, TaskBook, TaskTimeout, WorkerDied
from .threads import limit_blas_threads

__all__ = ["DaskExecutor"]

log = logging.getLogger("reachavoid.executor")

_TOPIC = "reachavoid-task"
_LIMITS: Any = None      # keeps the worker process's threadpoolctl limits alive
_RUNNING: set[str] = set()      # the tasks running in this worker process
_STOPPING: set[str] = set()     # those of them the service told to stop


# --- the worker side -------------------------------------------------------------------------


def _event(task_id: str, kind: str, value: Any) -> None:
    try:
        worker = get_worker()
        worker.log_event(_TOPIC, {"task": task_id, "kind": kind, "value": value, "worker": worker.address})
    except Exception:  # progress is best effort: never fail a computation over it
        log.debug("task event lost", exc_info=True)


def _stop_task(task_id: str) -> None:
    """Runs in a Dask worker (``Client.run``): tell the task, if it runs here, to stop."""
    if task_id in _RUNNING:
        _STOPPING.add(task_id)


def _invoke(fn: Callable[..., Any], payload: Any, task_id: str, report: bool, deadline_s: float | None) -> Any:
    """Runs on a Dask worker: one BLAS thread, a start event, then ``fn`` under the task's stop (its
    deadline; the cancel flag: the service's :func:`_stop_task`, or Dask's ``cancelled`` state of a
    released task)."""
    global _LIMITS
    if _LIMITS is None:
        _LIMITS = limit_blas_threads()
    worker = get_worker()
    state = worker.state.tasks.get(worker.get_current_task())
    _RUNNING.add(task_id)
    stop.begin(deadline_s, lambda: task_id in _STOPPING or (state is not None and state.state == "cancelled"))
    try:
        _event(task_id, START, os.getpid())
        if not report:
            return fn(payload)
        return fn(payload, progress=Reporter(task_id, _event))
    except stop.Cancelled:      # what a cancelled task returns is dropped: not an error for Dask to log
        return None
    finally:
        stop.end()
        _RUNNING.discard(task_id)
        _STOPPING.discard(task_id)


# --- the service side ------------------------------------------------------------------------


class DaskExecutor(TaskBook):
    """Tasks on a Dask cluster at ``address``, with a bounded queue and service-side timeouts.

    ``workers`` is the cluster's total thread count when ``start()`` connects (one
    task per thread); ``capacity = workers + queue_size``.  ``start()`` waits up to
    ``connect_timeout`` seconds for the scheduler and at least one worker.  A task told
    to stop is abandoned when it still runs ``stop_grace_s`` later.
    """

    def __init__(self, address: str, queue_size: int = 128, connect_timeout: float = 30.0,
                 stop_grace_s: float = 10.0) -> None:
        super().__init__()
        self.address = address
        self.queue_size = max(0, queue_size)
        self.connect_timeout = connect_timeout
        self.workers = 0
        self.capacity = self.queue_size
        self._client: Client | None = None
        self._inner: dict[str, Any] = {}
        self._timeouts: dict[str, float] = {}
        self._timers: dict[str, threading.Timer] = {}
        self._where: dict[str, str] = {}           # task -> the address of the worker running it
        self._stopping: dict[str, threading.Timer] = {}    # tasks told to stop -> their abandon timers
        self.stop_grace_s = stop_grace_s

    # lifecycle

    def start(self) -> None:
        """Connect, wait for a worker, and subscribe to the task events (again after a shutdown)."""
        client = Client(self.address, timeout=self.connect_timeout, set_as_default=False)
        try:
            client.wait_for_workers(1, timeout=self.connect_timeout)
            self.workers = max(1, sum(client.nthreads().values()))
        except BaseException:
            client.close()
            raise
        self.capacity = self.workers + self.queue_size
        client.subscribe_topic(_TOPIC, self._on_event)
        with self._lock:
            self._client = client
            self._closed = False

    def shutdown(self, grace_s: float = 0.0) -> None:
        """Stop accepting tasks, wait up to ``grace_s`` for running ones, cancel the rest, disconnect."""
        with self._lock:
            self._closed = True
            pending = [t.future for t in self._tasks.values()]
        if pending and grace_s > 0:
            wait(pending, timeout=grace_s)
        self.cancel_all()
        if self._client is not None:
            try:
                self._client.unsubscribe_topic(_TOPIC)
            except Exception:
                log.debug("could not unsubscribe", exc_info=True)
            self._client.close()

    def ready(self) -> bool:
        """Connected to the scheduler, and at least one worker is there."""
        client = self._client
        if self._closed or client is None or client.status != "running":
            return False
        return bool(client.scheduler_info(n_workers=1).get("workers"))

    # tasks

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None,
               task_id: str | None = None, on_start: OnStart | None = None,
               on_progress: OnProgress | None = None, deadline_s: float | None = None,
               priority: int = 0) -> Task:
        """Run ``fn(payload)`` (or ``fn(payload, progress=cb)`` with listeners) on the cluster.

        ``timeout`` (the service's) and ``deadline_s`` (the engine's) count from the start of each run
        on a worker; a higher ``priority`` runs first.
        """
        task = self._new_task(task_id)
        report = on_start is not None or on_progress is not None
        with self._lock:
            self._admit(task, on_start, on_progress)
            if timeout is not None:
                self._timeouts[task.id] = timeout
            client = self._client
            assert client is not None       # _admit refused the task otherwise
            try:
                inner = client.submit(_invoke, fn, payload, task.id, report, deadline_s, pure=False,
                                      priority=priority, key=f"{task.id}-{uuid.uuid4().hex[:8]}")
            except BaseException:
                self._forget(task.id)
                raise
            task.inner = inner
            self._inner[task.id] = inner
        inner.add_done_callback(lambda f: self._done(task, f))
        task.future.add_done_callback(lambda f: self._stop(task) if f.cancelled() else None)
        return task

    def _running(self) -> bool:
        return self._client is not None

    def _forget(self, task_id: str) -> None:
        """Drop the task's bookkeeping, its Dask future and its timers (the caller holds the lock)."""
        super()._forget(task_id)
        self._inner.pop(task_id, None)
        self._timeouts.pop(task_id, None)
        self._where.pop(task_id, None)
        for timers in (self._timers, self._stopping):
            timer = timers.pop(task_id, None)
            if timer is not None:
                timer.cancel()

    def _stop(self, task: Task) -> None:
        """The task was cancelled: one running on a worker is told to stop (it is freed when it returns,
        :meth:`_done`, or abandoned ``stop_grace_s`` later); any other is released on the cluster."""
        with self._lock:
            inner = self._inner.get(task.id)
            where = self._where.get(task.id)
            if inner is None or task.id in self._stopping:
                return
            running = task.started and where is not None and not inner.done()
            if running:
                timer = threading.Timer(self.stop_grace_s, self._abandon, args=(task, inner))
                timer.daemon = True
                self._stopping[task.id] = timer
        if not running:
            self._abandon(task, inner)
            return
        timer.start()
        client = self._client
        if client is not None and where is not None:
            threading.Thread(target=self._tell_stop, args=(client, task.id, where), daemon=True).start()

    @staticmethod
    def _tell_stop(client: Client, task_id: str, where: str) -> None:
        """Set the task's stop flag in the worker process that runs it (a round trip: off the caller's thread)."""
        try:
            client.run(_stop_task, task_id, workers=[where])
        except Exception:  # the worker is gone (then so is the task) or the client closed
            log.debug("could not tell %s to stop", task_id, exc_info=True)

    def _abandon(self, task: Task, inner: Any) -> None:
        """Release the task on the cluster and free its slot: it had not started, outran its timeout, or still
        runs ``stop_grace_s`` after it was told to stop (Dask cannot kill it; it runs on in the background)."""
        with self._lock:
            if inner is None or self._inner.get(task.id) is not inner:
                return
            if task.id in self._stopping:
                log.warning("task %s still ran %g s after it was told to stop; abandoned on its Dask worker",
                            task.id, self.stop_grace_s)
            self._forget(task.id)
        task.free()
        self._cancel(task, inner)

    @staticmethod
    def _cancel(task: Task, inner: Any) -> None:
        try:
            inner.cancel()
        except Exception:
            log.debug("could not cancel %s", task.id, exc_info=True)

    def _done(self, task: Task, inner: Any) -> None:
        """Client thread: map Dask's outcome onto the task's future."""
        with self._lock:
            if task.id not in self._inner or self._inner[task.id] is not inner:
                return      # an outcome of an earlier, released run
            self._forget(task.id)
        task.free()
        outer = task.future
        if outer.done():            # cancelled or timed out, and now stopped: drop what it left on the cluster
            self._cancel(task, inner)
            return
        status = inner.status
        if status == "cancelled":
            outer.cancel()
            return
        try:
            if status == "finished":
                outer.set_result(inner.result())
                return
            error = inner.exception()
        except CancelledError:
            outer.cancel()
            return
        except Exception as exc:  # the result could not be fetched (the connection broke)
            error = exc
        if isinstance(error, KilledWorker):
            outer.set_exception(WorkerDied(None))
        else:
            outer.set_exception(error)

    def _expire(self, task: Task, timeout: float) -> None:
        """Timer thread: the run outlived its timeout."""
        if task.future.done():
            return
        try:
            task.future.set_exception(TaskTimeout(timeout, stopped=False))
        except Exception:   # finished meanwhile
            return
        with self._lock:
            inner = self._inner.get(task.id)
        self._abandon(task, inner)

    def _on_event(self, event: tuple[float, dict[str, Any]]) -> None:
        """Client event loop: a worker's start or progress event."""
        msg = event[1]
        if msg["kind"] == START and msg.get("worker"):
            with self._lock:
                if msg["task"] in self._inner:
                    self._where[msg["task"]] = msg["worker"]
        self._deliver(msg["task"], msg["kind"], msg["value"])

    def _on_start_locked(self, task: Task) -> None:
        """A run started: (re)start its timeout timer (each rerun after a lost worker gets a full timeout)."""
        timeout = self._timeouts.get(task.id)
        if timeout is None:
            return
        old = self._timers.pop(task.id, None)
        if old is not None:
            old.cancel()
        timer = threading.Timer(timeout, self._expire, args=(task, timeout))
        timer.daemon = True
        self._timers[task.id] = timer
        timer.start()
