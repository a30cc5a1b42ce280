"""What every execution backend shares: the Executor protocol, tasks, their outcomes, progress.

The service only sees :class:`Executor`: ``submit(fn, payload, timeout=...)``
returns a :class:`Task` whose ``future`` is a :class:`concurrent.futures.Future`.
Backends: :class:`worker.execution.pool.PoolExecutor` (local worker processes,
the default) and :class:`worker.execution.dask_cluster.DaskExecutor`.

A task's future ends in one of::

    result               what ``fn`` returned (plain data)
    TaskTimeout          it outlived its timeout; its worker was killed and replaced
    WorkerDied           the worker process died under it (signal, os._exit, OOM kill)
    CancelledError       it was cancelled: a running task is told to stop (its cancel flag, which the
                         engine checks: :mod:`worker.engine.support.stop`) and its worker lives on;
                         only one still running ``stop_grace_s`` later has its worker killed
    any other exception  raised by ``fn`` itself (pickled back from the worker)

A task's ``freed`` future is done once no worker runs it any more: with its
outcome (the local pool frees it just before, so that a scheduler's next task
reaches the worker first), or later for a cancelled task that is still stopping.  A scheduler hands
a backend no more tasks than it has workers free (:mod:`service.scheduler`).

``submit`` itself raises :class:`QueueFull` when ``capacity`` tasks are
already queued or running.
"""

from __future__ import annotations

import itertools
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, Protocol

__all__ = ["PROGRESS", "START", "Executor", "OnProgress", "OnStart", "QueueFull", "Reporter", "SendEvent", "Task",
           "TaskBook", "TaskTimeout", "WorkerDied", "ping"]

log = logging.getLogger("reachavoid.executor")

START, PROGRESS = "start", "progress"     # the kinds of event a worker sends about a task

OnStart = Callable[[int], None]
OnProgress = Callable[[float], None]


class QueueFull(Exception):
    """The bounded queue is full; try again later."""

    def __init__(self, capacity: int) -> None:
        super().__init__(f"the queue is full ({capacity} tasks queued or running)")
        self.capacity = capacity


class TaskTimeout(Exception):
    """The task ran past its hard timeout; its worker was stopped (``stopped``) or the task abandoned."""

    def __init__(self, timeout: float, stopped: bool = True) -> None:
        how = ("its worker process was stopped" if stopped
               else "it was abandoned (its Dask worker finishes it in the background)")
        super().__init__(f"the computation ran longer than {timeout:g} s and {how}")
        self.timeout = timeout


class WorkerDied(Exception):
    """The worker process running the task terminated abnormally."""

    def __init__(self, exitcode: int | None) -> None:
        how = (f"killed by signal {-exitcode}" if exitcode is not None and exitcode < 0
               else f"exited with code {exitcode}")
        super().__init__(f"the worker process running this computation died ({how}); "
                         "it has been replaced, other work is unaffected")
        self.exitcode = exitcode


class Task:
    """A submitted task: ``id``, a ``future`` for its outcome, and ``cancel()``."""

    def __init__(self, task_id: str) -> None:
        self.id = task_id
        self.future: Future[Any] = Future()
        self.inner: Any = None          # the backend's own handle (Dask's future), once submitted
        self.started = False
        self.freed: Future[None] = Future()

    def free(self) -> None:
        """The backend's side: no worker runs this task any more."""
        if not self.freed.done():
            self.freed.set_result(None)

    def cancel(self) -> bool:
        """Cancel the task (a running one is told to stop); False if already finished."""
        return self.future.cancel()


class Executor(Protocol):
    """What the service needs from an execution backend."""

    workers: int
    capacity: int

    def start(self) -> None: ...

    def shutdown(self, grace_s: float = 0.0) -> None: ...

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None,
               task_id: str | None = None, on_start: OnStart | None = None,
               on_progress: OnProgress | None = None, deadline_s: float | None = None,
               priority: int = 0) -> Task: ...

    def in_flight(self) -> int: ...

    def ready(self) -> bool: ...

    def cancel_all(self) -> None:
        """Cancel every task in flight (running ones have their workers stopped)."""
        ...

    def task_pid(self, task_id: str) -> int | None:
        """The pid of the process running a task submitted with a listener, once known (None if not)."""
        ...


class TaskBook:
    """The bookkeeping both backends share: tasks in flight, their listeners and pids, the bounded queue.

    A backend subclasses it, calls :meth:`_admit` under ``self._lock`` when a task
    is submitted, :meth:`_forget` when it ends, and :meth:`_deliver` with each
    worker event (its listener runs outside the lock).
    """

    workers: int
    capacity: int

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._tasks: dict[str, Task] = {}
        self._listeners: dict[str, tuple[OnStart | None, OnProgress | None]] = {}
        self._pids: dict[str, int] = {}
        self._closed = False
        self._ids = itertools.count(1)

    def in_flight(self) -> int:
        """Tasks queued or running."""
        return len(self._tasks)

    def task_pid(self, task_id: str) -> int | None:
        """The pid of the process running a task submitted with ``on_start``/``on_progress``, once known."""
        return self._pids.get(task_id)

    def _new_task(self, task_id: str | None) -> Task:
        return Task(task_id or f"task-{next(self._ids)}")

    def _admit(self, task: Task, on_start: OnStart | None, on_progress: OnProgress | None) -> None:
        """Register a submitted task (the caller holds the lock); ``RuntimeError`` or :class:`QueueFull`."""
        if self._closed or not self._running():
            raise RuntimeError("the executor is not running")
        if len(self._tasks) >= self.capacity:
            raise QueueFull(self.capacity)
        self._tasks[task.id] = task
        if on_start is not None or on_progress is not None:
            self._listeners[task.id] = (on_start, on_progress)

    def _running(self) -> bool:
        """Whether the backend is connected/started (the caller holds the lock)."""
        raise NotImplementedError

    def _forget(self, task_id: str) -> None:
        """Drop the task's bookkeeping (the caller holds the lock)."""
        self._tasks.pop(task_id, None)
        self._listeners.pop(task_id, None)
        self._pids.pop(task_id, None)

    def cancel_all(self) -> None:
        """Cancel every task in flight (running ones have their workers stopped): a shutdown's end."""
        with self._lock:
            leftover = list(self._tasks.values())
        for task in leftover:
            task.future.cancel()

    def _deliver(self, task_id: str, kind: str, value: Any) -> Task | None:
        """A worker's event: record a start (pid), call the task's listener; the task, or None if unknown."""
        with self._lock:
            task = self._tasks.get(task_id)
            if task is None:
                return None
            listener = self._listeners.get(task_id)
            if kind == START:
                task.started = True
                self._pids[task_id] = value
                self._on_start_locked(task)
        if listener is not None:
            on_start, on_progress = listener
            try:
                if kind == START and on_start is not None:
                    on_start(value)
                elif kind == PROGRESS and on_progress is not None:
                    on_progress(value)
            except Exception:
                log.exception("task listener failed")
        return task

    def _on_start_locked(self, task: Task) -> None:
        """Hook: the task started running on a worker (the caller holds the lock)."""


SendEvent = Callable[[str, str, Any], None]     # (task_id, kind, value): how a worker reports


class Reporter:
    """The progress callback handed to ``fn`` in a worker (any backend); throttled to 1% steps."""

    def __init__(self, task_id: str, send: SendEvent) -> None:
        self.task_id = task_id
        self.send = send
        self.last = 0.0

    def __call__(self, fraction: float) -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        if fraction >= 1.0 or fraction - self.last >= 0.01:
            self.last = fraction
            self.send(self.task_id, PROGRESS, fraction)


def ping(_payload: Any = None) -> int:
    """The worker's pid (used to wait for the pool to come up)."""
    return os.getpid()
