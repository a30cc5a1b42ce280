"""The local backend: worker processes, each on a pipe of its own, with hard timeouts, crash recovery
and cooperative stops.

Implements :class:`worker.execution.base.Executor`; the outcomes a task's future can end in are
listed there.  A task costs one pickled message to an idle worker and one back.  One monitor
thread does all of it: ``submit`` only queues the call and wakes the monitor (so a large payload is
never pickled on the caller's thread, the service's event loop), which pickles it onto an idle
worker's pipe (and announces the task's start), reads every worker's answers and progress, and
watches the processes (their sentinels) and the hard timeouts.  A task that ends frees its worker
before its outcome is delivered: the scheduler's next task, submitted from the monitor itself
(no wake-up), goes straight onto that worker's pipe.  A general-purpose pool (pebble,
which this replaced) puts a dispatcher thread, a pipe shared by all workers with a lock and an
acknowledgement, and a separate event queue in between: measured 2.0 ms against 0.8 ms for the
round trip of a small query.
"""

from __future__ import annotations

import ctypes
import logging
import math
import multiprocessing
import os
import signal
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from multiprocessing.reduction import ForkingPickler
from typing import Any

from ..engine.support import cores, stop
from .base import START, OnProgress, OnStart, Reporter, Task, TaskBook, TaskTimeout, WorkerDied
from .lifeline import die_with
from .threads import limit_blas_threads

__all__ = ["PoolExecutor"]

log = logging.getLogger("reachavoid.executor")

_READY, _DONE = "ready", "done"     # besides PROGRESS, what a worker sends
_POLL_S = 0.1                        # the monitor's longest wait: how late a timeout or a stop's last resort fires
_STOPPING_S = 0.5                    # at a shutdown, how long tasks already cancelled get to stop
_RESTART_DELAY_S = 1.0               # a worker that died before it was ready is replaced after this
_QUIET_S = 0.02                      # a worker this long without a task lends its core

# --- the worker side -------------------------------------------------------------------------


def _serve(conn: Connection, flags: Any, quiet: Any, index: int, initializer: Callable[[], None] | None,
           service_pid: int, nice: int) -> None:
    """A worker process: set up, say it is ready, then run one task at a time until the pipe closes.

    Setup: exit with the service, at once on SIGTERM (a worker holds nothing to clean up, and
    Python-level handlers do not run inside a long native call), the CPU priority (``nice``), one
    BLAS thread, the user initializer.  Each task runs under its stop (its deadline and its cancel
    flag, one byte of ``flags``; :mod:`worker.engine.support.stop`).  Its entry of ``quiet`` (shared
    by the pool's workers) holds since when it has had no task (0 while it runs one), so that a task
    can borrow the cores of workers quiet for a while (:mod:`worker.engine.support.cores`).
    """
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    die_with(service_pid)
    if nice:
        os.nice(nice)
    limits = limit_blas_threads()   # noqa: F841  (kept alive for the process's life)
    cores.lend(lambda: _quiet_others(quiet, index))
    quiet[index] = time.monotonic()
    if initializer is not None:
        initializer()
    pid = os.getpid()
    conn.send((_READY, None, pid))
    while True:
        try:
            message = conn.recv_bytes()
        except (EOFError, OSError):
            return
        quiet[index] = 0.0              # busy from here: unpickling may import fn's module first
        fn, payload, task_id, report, slot, deadline_s = ForkingPickler.loads(message)
        stop.begin(deadline_s, _flag(flags, slot))
        try:
            if report:
                value = fn(payload, progress=Reporter(task_id, lambda t, kind, v: conn.send((kind, t, v))))
            else:
                value = fn(payload)
            reply: tuple[Any, ...] = (_DONE, task_id, True, value)
        except Exception as exc:        # the task's own error goes back to the caller, with its traceback
            exc.traceback = traceback.format_exc()      # type: ignore[attr-defined]
            reply = (_DONE, task_id, False, exc)
        finally:
            quiet[index] = time.monotonic()
            stop.end()
        try:
            conn.send(reply)
        except Exception as exc:        # an answer that cannot be pickled
            conn.send((_DONE, task_id, False, RuntimeError(f"the task's answer could not be sent back: {exc!r}")))


def _quiet_others(quiet: Any, index: int) -> int:
    """The other workers without a task for at least ``_QUIET_S``: under load a worker waits for its next
    task a millisecond or so, which does not count (its core is about to be busy again)."""
    now = time.monotonic()
    return sum(1 for i, since in enumerate(quiet[:]) if i != index and 0.0 < since <= now - _QUIET_S)


def _flag(flags: Any, slot: int) -> Callable[[], bool] | None:
    """The task's cancel check: its byte of the shared flags."""
    return (lambda: flags[slot] != 0) if slot >= 0 else None


# --- the parent side -------------------------------------------------------------------------


@dataclass(eq=False)
class _Worker:
    """A worker process, its pipe, and the task it runs."""

    process: BaseProcess
    conn: Connection
    index: int                       # its entry of the pool's quiet times
    ready: bool = False
    task: Task | None = None
    slot: int = -1
    timeout: float | None = None
    timeout_at: float = math.inf     # monotonic: its task's hard timeout
    kill_at: float = math.inf        # monotonic: the last resort for a cancelled task still running
    killed: str = ""                 # why the parent killed it: "timeout" or "stopped"
    gone: bool = False               # its pipe reached its end


@dataclass(eq=False)
class _Pending:
    task: Task
    call: tuple[Any, ...]       # what the worker runs: (fn, payload, task id, report, slot, deadline_s)
    timeout: float | None
    slot: int


class PoolExecutor(TaskBook):
    """``workers`` processes (default ``os.cpu_count()``) started by ``start()`` with the ``context``
    start method ("forkserver" or "spawn"; never fork, which can deadlock a threaded server).

    With forkserver, ``preload`` modules are imported once in the fork server so a replaced worker
    starts warm.  ``capacity = workers + queue_size`` tasks may be queued or running at once.

    Cancelling a running task sets its byte in a shared-memory array (one slot per task in flight)
    that the engine checks (:mod:`worker.engine.support.stop`): the task returns within a fraction
    of a second and its worker keeps its caches.  A task still running ``stop_grace_s`` later has
    its worker killed and replaced.  ``nice`` lowers the workers' CPU priority (the bulk lane's
    pool runs at ``nice`` 10).
    """

    def __init__(self, workers: int | None = None, queue_size: int = 128, context: str = "forkserver",
                 initializer: Callable[[], None] | None = None, preload: Sequence[str] = (),
                 nice: int = 0, stop_grace_s: float = 10.0) -> None:
        if context not in ("forkserver", "spawn"):
            raise ValueError("context: must be 'forkserver' or 'spawn'")
        super().__init__()
        self.workers = workers or os.cpu_count() or 1
        self.capacity = self.workers + max(0, queue_size)
        self._ctx: Any = multiprocessing.get_context(context)
        self._preload = list(preload)
        self._initializer = initializer
        self.nice = nice
        self.stop_grace_s = stop_grace_s
        self._flags: Any = self._ctx.RawArray(ctypes.c_ubyte, self.capacity)
        self._quiet: Any = self._ctx.RawArray(ctypes.c_double, self.workers)   # per worker: no task since (0: busy)
        self._free_slots = list(range(self.capacity))
        self._pool: list[_Worker] = []
        self._pending: deque[_Pending] = deque()
        self._on: dict[str, _Worker] = {}           # task id -> the worker running it
        self._handed: list[tuple[str, int]] = []    # tasks handed to a worker, their start not yet announced
        self._restarts: list[float] = []            # monotonic times at which to start a replacement
        self._started = False
        self._monitor: threading.Thread | None = None
        self._wake_r, self._wake_w = os.pipe()       # submit -> monitor: work is queued
        os.set_blocking(self._wake_w, False)

    # lifecycle

    def start(self) -> None:
        """Start the workers and the monitor, and wait until every worker is ready (again after a shutdown)."""
        if self._preload and self._ctx.get_start_method() == "forkserver":
            self._ctx.set_forkserver_preload(self._preload)
        with self._lock:
            self._closed = False
            self._pool = []
            for _ in range(self.workers):
                self._pool.append(self._spawn())
        for w in list(self._pool):
            if not w.conn.poll(300):
                raise RuntimeError("a worker process did not start within 300 s")
            self._receive(w)
        with self._lock:
            self._started = True
        self._monitor = threading.Thread(target=self._watch, name="executor-monitor", daemon=True)
        self._monitor.start()

    def shutdown(self, grace_s: float = 0.0) -> None:
        """Stop accepting tasks, let running ones finish for up to ``grace_s``, then stop the workers.

        Tasks still unfinished afterwards are cancelled.
        """
        with self._lock:
            self._closed = True
            pending = [p.task for p in self._pending]
        for task in pending:
            task.future.cancel()
        end = time.monotonic() + grace_s
        while time.monotonic() < end and self._on:
            if all(t.future.done() for t in self._on_tasks()):    # only cancelled ones, stopping
                end = min(end, time.monotonic() + _STOPPING_S)
            time.sleep(0.02)
        with self._lock:
            self._started = False
            workers = list(self._pool)
        for w in workers:
            _kill(w.process)
        if self._monitor is not None:
            self._monitor.join(timeout=5.0)
            self._monitor = None
        for w in workers:
            w.process.join(timeout=5.0)
            w.conn.close()
        with self._lock:
            self._pool, self._restarts = [], []
            stopped = [(w.task, w.slot) for w in workers if w.task is not None]
            for task, slot in stopped:
                self._release(task, slot)
        for task, _ in stopped:
            task.future.cancel()
            task.free()
        self.cancel_all()

    def _on_tasks(self) -> list[Task]:
        with self._lock:
            return [w.task for w in self._on.values() if w.task is not None]

    def ready(self) -> bool:
        """Whether tasks can be accepted now."""
        with self._lock:
            return self._started and not self._closed

    def _running(self) -> bool:
        return self._started

    # tasks

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None,
               task_id: str | None = None, on_start: OnStart | None = None,
               on_progress: OnProgress | None = None, deadline_s: float | None = None,
               priority: int = 0) -> Task:
        """Queue ``fn(payload)`` with a hard ``timeout`` (seconds from the start of its run) and the
        engine's own ``deadline_s`` (the same; ``priority`` is the scheduler's business here).

        With ``on_progress`` the call is ``fn(payload, progress=cb)``.  ``on_start(pid)`` (when the
        monitor has handed the task to worker ``pid``) and ``on_progress(fraction)`` run in the
        monitor thread; events still in flight when the task finishes are dropped.  ``fn`` and
        ``payload`` must be picklable and ``fn`` importable by the workers.
        """
        task = self._new_task(task_id)
        report = on_progress is not None
        with self._lock:
            self._admit(task, on_start, on_progress)
            slot = self._free_slots.pop() if self._free_slots else -1
            self._pending.append(_Pending(task, (fn, payload, task.id, report, slot, deadline_s), timeout, slot))
        if threading.current_thread() is not self._monitor:    # the monitor assigns what it queued itself
            self._wake()
        task.future.add_done_callback(lambda f: self._stop(task) if f.cancelled() else None)
        return task

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"!")
        except BlockingIOError:          # the pipe is full: the monitor has been woken already
            pass

    def _assign(self) -> list[tuple[Task, BaseException | None]]:
        """Hand queued tasks to idle workers (the monitor, holding the lock); the ones it dropped (cancelled
        while they waited, or not picklable), to end once the lock is released (:func:`_end`: freeing
        one may submit the next task)."""
        dropped: list[tuple[Task, BaseException | None]] = []
        while self._pending:
            idle = next((w for w in self._pool if w.ready and w.task is None and not w.killed), None)
            if idle is None:
                break
            item = self._pending.popleft()
            if item.task.future.done():          # cancelled while it waited
                self._release(item.task, item.slot)
                dropped.append((item.task, None))
                continue
            try:
                message = bytes(ForkingPickler.dumps(item.call))
            except Exception as exc:             # fn or payload cannot be pickled: the task fails
                self._release(item.task, item.slot)
                dropped.append((item.task, exc))
                continue
            if item.slot >= 0:
                self._flags[item.slot] = 0
            try:
                idle.conn.send_bytes(message)
            except OSError:                      # the worker just died: the monitor replaces it
                idle.ready = False
                self._pending.appendleft(item)
                continue
            idle.task, idle.slot, idle.timeout = item.task, item.slot, item.timeout
            idle.timeout_at = math.inf if item.timeout is None else time.monotonic() + item.timeout
            item.task.started = True
            self._pids[item.task.id] = idle.process.pid or 0
            self._on[item.task.id] = idle
            self._handed.append((item.task.id, idle.process.pid or 0))
        return dropped

    def _settle(self, dropped: list[tuple[Task, BaseException | None]]) -> None:
        """After :meth:`_assign`, with the lock released: end the dropped tasks, announce the started ones
        (their ``on_start``; a task's start is its hand-over, with no message from the worker)."""
        _end(dropped)
        with self._lock:
            handed, self._handed = self._handed, []
        for task_id, pid in handed:
            self._deliver(task_id, START, pid)

    def _stop(self, task: Task) -> None:
        """A cancelled task: drop it if it waits, else set its flag and arm the last resort."""
        with self._lock:
            queued = next((p for p in self._pending if p.task is task), None)
            if queued is not None:
                self._pending.remove(queued)
                self._release(task, queued.slot)
            elif (w := self._on.get(task.id)) is not None:
                self._flags[w.slot] = 1
                w.kill_at = time.monotonic() + self.stop_grace_s
        if queued is not None:
            task.free()

    def _release(self, task: Task, slot: int) -> None:
        """The task is no longer queued or running: its bookkeeping and cancel slot go (the caller holds
        the lock, and calls ``task.free()`` once it has let go of it)."""
        self._forget(task.id)
        self._on.pop(task.id, None)
        if slot >= 0:
            self._free_slots.append(slot)

    # the monitor thread

    def _spawn(self) -> _Worker:
        """A new worker process, on the first entry of the quiet times no live worker holds (a dead one's
        is cleared: not quiet until the new one says so)."""
        index = min(set(range(self.workers)) - {w.index for w in self._pool})
        self._quiet[index] = 0.0
        parent, child = self._ctx.Pipe()
        process = self._ctx.Process(target=_serve, name="reachavoid-worker", daemon=True,
                                    args=(child, self._flags, self._quiet, index, self._initializer, os.getpid(),
                                          self.nice))
        process.start()
        child.close()
        return _Worker(process, parent, index)

    def _watch(self) -> None:
        """Read the workers' messages, notice dead workers, enforce timeouts and last resorts, replace workers."""
        while True:
            with self._lock:
                if not self._started:
                    return
                workers = list(self._pool)
                now = time.monotonic()
                due = min([_POLL_S] + [min(w.timeout_at, w.kill_at) - now for w in workers]
                          + [t - now for t in self._restarts])
            ready = wait([w.conn for w in workers] + [w.process.sentinel for w in workers] + [self._wake_r],
                         max(due, 0.0))
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
                with self._lock:
                    dropped = self._assign()
                self._settle(dropped)
            for w in workers:
                if w.conn in ready and not w.gone:
                    self._receive(w)
            for w in workers:
                if w.process.sentinel in ready:
                    while not w.gone and w.conn.poll():     # what it sent before it died
                        self._receive(w)
                    self._died(w)
            if self._pending:                                # queued from this thread (a freed task's successor)
                with self._lock:
                    dropped = self._assign()
                self._settle(dropped)
            now = time.monotonic()
            with self._lock:
                for w in self._pool:
                    if not w.killed and (now >= w.timeout_at or now >= w.kill_at):
                        w.killed = "timeout" if now >= w.timeout_at else "stopped"
                        _kill(w.process)
                while self._restarts and self._restarts[0] <= now and not self._closed:
                    self._restarts.pop(0)
                    self._pool.append(self._spawn())

    def _receive(self, w: _Worker) -> None:
        """One message from worker ``w``: ready, a task's start, progress or answer."""
        try:
            kind, task_id, value, *rest = w.conn.recv()
        except (EOFError, OSError):
            w.gone = True               # it died: its sentinel says so
            return
        except Exception as exc:        # an answer that does not unpickle here
            kind, task_id, value, rest = _DONE, w.task.id if w.task else None, False, [
                RuntimeError(f"the task's answer could not be read: {exc!r}")]
        if kind == _READY:
            with self._lock:
                w.ready = True
                dropped = self._assign()
            self._settle(dropped)
        elif kind == _DONE:
            with self._lock:
                task = w.task
                if task is None or task.id != task_id:
                    return
                self._release(task, w.slot)
                w.task, w.slot, w.timeout_at, w.kill_at = None, -1, math.inf, math.inf
            task.free()         # a scheduler submits its next task now, from this thread: it is handed
            with self._lock:    # to the worker before the answer is delivered (whose callbacks take a while)
                dropped = self._assign()
            self._settle(dropped)
            if not task.future.done():
                if value:
                    task.future.set_result(rest[0])
                else:
                    task.future.set_exception(rest[0])
        else:                           # PROGRESS
            self._deliver(task_id, kind, value)

    def _died(self, w: _Worker) -> None:
        """A worker process ended: its task's outcome, and a replacement."""
        w.process.join()
        with self._lock:
            if w not in self._pool:
                return
            self._pool.remove(w)
            task = w.task
            if task is not None:
                self._release(task, w.slot)
            if not self._closed:
                if not w.ready:
                    log.error("a worker process exited (code %s) before it was ready; retrying in %g s",
                              w.process.exitcode, _RESTART_DELAY_S)
                self._restarts.append(time.monotonic() + (0.0 if w.ready else _RESTART_DELAY_S))
                self._restarts.sort()
        w.conn.close()
        if task is None:
            return
        if not task.future.done():
            if w.killed == "timeout":
                task.future.set_exception(TaskTimeout(w.timeout or 0.0))
            elif self._closed:
                task.future.cancel()
            else:
                task.future.set_exception(WorkerDied(w.process.exitcode))
        task.free()


def _end(dropped: list[tuple[Task, BaseException | None]]) -> None:
    """Tasks :meth:`PoolExecutor._assign` dropped: a pickling error onto the future, then freed."""
    for task, error in dropped:
        if error is not None and not task.future.done():
            task.future.set_exception(error)
        task.free()


def _kill(process: BaseProcess) -> None:
    try:
        process.kill()
    except (OSError, ValueError):   # already gone, or already closed
        pass
