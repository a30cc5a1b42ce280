"""The local backend: a pebble process pool with a bounded queue, hard timeouts, crash recovery.

Implements :class:`worker.execution.base.Executor`; the outcomes a task's
future can end in are listed there.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.managers import SyncManager
from typing import Any

from pebble import ProcessExpired, ProcessPool

from ..engine.support import stop
from .base import START, OnProgress, OnStart, Reporter, Task, TaskBook, TaskTimeout, WorkerDied, ping
from .lifeline import die_with
from .threads import limit_blas_threads

__all__ = ["PoolExecutor"]

log = logging.getLogger("reachavoid.executor")

# --- the worker side -------------------------------------------------------------------------

_EVENTS: Any = None      # a Manager queue proxy: (task_id, kind, value) events to the parent
_LIMITS: Any = None      # keeps the threadpoolctl limits alive
_FLAGS: Any = None       # the service's cancel flags: shared memory, one byte per task slot


def _worker_init(events: Any, flags: Any, initializer: Callable[[], None] | None, service_pid: int,
                 nice: int) -> None:
    """Runs once in every worker process: exit with the service, at once on SIGTERM, the CPU priority
    (``nice``), one BLAS thread, the event queue and cancel flags, the user initializer.

    pebble's worker handles SIGTERM in Python, which runs only between bytecodes: a worker inside
    a long numpy or numba call ignored it, and pebble waited 3 s before its SIGKILL on every
    cancel, timeout and shutdown.  A worker holds nothing to clean up, so the default action is right.
    """
    global _EVENTS, _LIMITS, _FLAGS
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with(service_pid)
    if nice:
        os.nice(nice)
    _LIMITS = limit_blas_threads()
    _EVENTS = events
    _FLAGS = flags
    if initializer is not None:
        initializer()


def _send(task_id: str, kind: str, value: Any) -> None:
    try:
        _EVENTS.put((task_id, kind, value))
    except Exception:  # progress is best effort: never fail a computation over it
        log.debug("progress event lost", exc_info=True)


def _invoke(fn: Callable[..., Any], payload: Any, task_id: str, report: bool, slot: int,
            deadline_s: float | None) -> Any:
    """Runs in the worker: ``fn(payload)``, or ``fn(payload, progress=...)`` when reporting, under the
    task's stop (its deadline, ``deadline_s`` from now, and its cancel flag)."""
    flags = _FLAGS
    stop.begin(deadline_s, (lambda: flags[slot] != 0) if slot >= 0 and flags is not None else None)
    try:
        if not report:
            return fn(payload)
        _send(task_id, START, os.getpid())
        return fn(payload, progress=Reporter(task_id, _send))
    finally:
        stop.end()


# --- the parent side -------------------------------------------------------------------------


class PoolExecutor(TaskBook):
    """A pebble process pool with a bounded queue, hard timeouts, crash recovery and progress relay.

    ``workers`` processes (default ``os.cpu_count()``) are started by ``start()``
    with the ``context`` start method ("forkserver" or "spawn"; never fork, which
    can deadlock a threaded server).  With forkserver, ``preload`` modules are
    imported once in the fork server so a replaced worker starts warm.
    ``capacity = workers + queue_size`` tasks may be queued or running at once.
    Progress and start events travel through a ``multiprocessing`` Manager queue
    (per-process connections: a worker killed mid-message breaks nobody else).

    Cancelling a running task sets its byte in a shared-memory array (one slot per task
    in flight) that the engine checks (:mod:`worker.engine.support.stop`): the task
    returns within a fraction of a second and its worker keeps its caches.  A task
    still running ``stop_grace_s`` later has its worker killed and replaced.  ``nice``
    lowers the workers' CPU priority (the bulk lane's pool runs at ``nice`` 10).
    """

    def __init__(self, workers: int | None = None, queue_size: int = 128, context: str = "forkserver",
                 initializer: Callable[[], None] | None = None, preload: Sequence[str] = (),
                 nice: int = 0, stop_grace_s: float = 10.0) -> None:
        if context not in ("forkserver", "spawn"):
            raise ValueError("context: must be 'forkserver' or 'spawn'")
        super().__init__()
        self.workers = workers or os.cpu_count() or 1
        self.capacity = self.workers + max(0, queue_size)
        self._ctx = multiprocessing.get_context(context)
        self._preload = list(preload)
        self._initializer = initializer
        self._pool: ProcessPool | None = None
        self._manager: Any = None
        self._events: Any = None
        self._relay: threading.Thread | None = None
        self.nice = nice
        self.stop_grace_s = stop_grace_s
        self._flags: Any = self._ctx.RawArray(ctypes.c_ubyte, self.capacity)
        self._free_slots = list(range(self.capacity))
        self._slots: dict[str, int] = {}

    # lifecycle

    def start(self) -> None:
        """Start the event relay and the pool, and wait until a worker answers (again after a shutdown)."""
        with self._lock:
            self._closed = False
            self._pool = None
        if self._preload and self._ctx.get_start_method() == "forkserver":
            self._ctx.set_forkserver_preload(self._preload)
        self._manager = SyncManager(ctx=self._ctx)
        self._manager.start(die_with, (os.getpid(),))
        self._events = self._manager.Queue()
        self._relay = threading.Thread(target=self._relay_events, name="executor-events", daemon=True)
        self._relay.start()
        with self._lock:
            pool = self._ensure_pool()
        for f in [pool.schedule(ping) for _ in range(self.workers)]:
            f.result(timeout=300)

    def shutdown(self, grace_s: float = 0.0) -> None:
        """Stop accepting tasks, let running ones finish for up to ``grace_s``, then stop the workers.

        Tasks still unfinished afterwards are cancelled.
        """
        with self._lock:
            self._closed = True
            pool = self._pool
        if pool is not None:
            pool.close()
            try:
                pool.join(timeout=grace_s)
            except TimeoutError:
                pool.stop()
                pool.join()
        self.cancel_all()
        if self._events is not None:
            try:
                self._events.put(None)
            except Exception:
                log.debug("event queue already gone", exc_info=True)
        if self._relay is not None:
            self._relay.join(timeout=2.0)
        if self._manager is not None:
            self._manager.shutdown()

    def ready(self) -> bool:
        """Whether tasks can be accepted now (a broken pool is replaced on the spot)."""
        with self._lock:
            if self._closed or self._pool is None:
                return False
            return self._ensure_pool().active

    # tasks

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None,
               task_id: str | None = None, on_start: OnStart | None = None,
               on_progress: OnProgress | None = None, deadline_s: float | None = None,
               priority: int = 0) -> Task:
        """Queue ``fn(payload)`` with a hard ``timeout`` (seconds from the start of its run) and the
        engine's own ``deadline_s`` (the same; ``priority`` is the scheduler's business here).

        With ``on_start`` or ``on_progress`` the call is ``fn(payload, progress=cb)``, and
        ``on_start(pid)`` / ``on_progress(fraction)`` run in a parent thread; events still in
        flight when the task finishes are dropped.  ``fn`` and ``payload`` must be picklable
        and ``fn`` importable by the workers.
        """
        task = self._new_task(task_id)
        report = on_start is not None or on_progress is not None
        with self._lock:
            self._admit(task, on_start, on_progress)
            slot = self._free_slots.pop() if self._free_slots else -1
            if slot >= 0:
                self._flags[slot] = 0
                self._slots[task.id] = slot
            try:
                self._schedule(task, (fn, payload, task.id, report, slot, deadline_s), timeout, retry=True)
            except BaseException:
                self._forget(task.id)
                raise
        task.future.add_done_callback(lambda f: self._stop(task, slot) if f.cancelled() else None)
        return task

    def _stop(self, task: Task, slot: int) -> None:
        """A cancelled task: drop it if it waits in the pool, else set its flag and arm the last resort."""
        inner = task.inner
        if inner is None or inner.done():
            return
        if slot < 0 or not (task.started or inner.running()):
            inner.cancel()
            return
        self._flags[slot] = 1
        timer = threading.Timer(self.stop_grace_s, lambda: None if inner.done() else inner.cancel())
        timer.daemon = True
        timer.start()

    def _forget(self, task_id: str) -> None:
        """Drop the task's bookkeeping and free its cancel slot (the caller holds the lock)."""
        super()._forget(task_id)
        slot = self._slots.pop(task_id, None)
        if slot is not None:
            self._free_slots.append(slot)

    def _running(self) -> bool:
        return self._pool is not None

    def _schedule(self, task: Task, args: tuple[Any, ...], timeout: float | None, retry: bool) -> None:
        """Hand the task to the current pool (the caller holds the lock)."""
        try:
            inner = self._ensure_pool().schedule(_invoke, args=args, timeout=timeout)
        except RuntimeError:  # the pool broke since the check: replace it once
            inner = self._ensure_pool().schedule(_invoke, args=args, timeout=timeout)
        task.inner = inner
        inner.add_done_callback(lambda f: self._done(task, f, args, timeout, retry))

    def _done(self, task: Task, inner: Future[Any], args: tuple[Any, ...], timeout: float | None, retry: bool) -> None:
        """Pool thread: map the backend's outcome onto the task's future."""
        error = None if inner.cancelled() else inner.exception()
        if isinstance(error, BrokenProcessPool) and retry and not task.started and not task.future.done():
            # pebble gives up on the whole pool when a worker dies while no task runs;
            # the tasks it dropped never started, so they go to a fresh pool once.
            with self._lock:
                if not self._closed:
                    log.warning("process pool broken; retrying task %s on a new pool", task.id)
                    self._schedule(task, args, timeout, retry=False)
                    return
        with self._lock:
            self._forget(task.id)
        task.free()
        outer = task.future
        if outer.done():
            return
        if inner.cancelled() or (self._closed and isinstance(error, BrokenProcessPool)):
            outer.cancel()   # cancelled, or dropped by a shutdown
        elif error is None:
            outer.set_result(inner.result())
        elif isinstance(error, TimeoutError):
            outer.set_exception(TaskTimeout(timeout or 0.0))
        elif isinstance(error, ProcessExpired):
            outer.set_exception(WorkerDied(error.exitcode))
        else:
            outer.set_exception(error)

    def _ensure_pool(self) -> ProcessPool:
        """The running pool, replacing one that pebble marked broken (the caller holds the lock)."""
        pool = self._pool
        if pool is not None and pool.active:
            return pool
        if pool is not None:
            log.warning("process pool broken (a worker died while idle); starting a new one")
            threading.Thread(target=_stop_pool, args=(pool,), daemon=True).start()
        self._pool = ProcessPool(max_workers=self.workers, initializer=_worker_init,
                                 initargs=(self._events, self._flags, self._initializer, os.getpid(), self.nice),
                                 context=self._ctx)
        return self._pool

    def _relay_events(self) -> None:
        """Parent thread: deliver the workers' start/progress events to the listeners."""
        while True:
            try:
                event = self._events.get()
            except (EOFError, OSError):
                return
            if event is None:
                return
            self._deliver(*event)


def _stop_pool(pool: ProcessPool) -> None:
    pool.stop()
    pool.join()
