"""Lanes and fair share: the service's own queues in front of the executors (plain Python, no numerics).

Every computation gets a lane before it runs, by its predicted cost (the
engine's time model, :mod:`worker.engine.support.costs`, scaled per method by
what the workers measured): ``interactive`` below ``interactive_max_s``,
``bulk`` above.  Each lane has its own executor (on the local pool: its own
worker processes, the bulk ones at a lower CPU priority) and hands it a task
only when one of its workers is free, so nothing waits inside a backend behind
work it cannot overtake.  Within a lane every client (an API key's name, or the
remote address) has its own queue; a free worker takes the next task of the
waiting client with the fewest tasks running in the lane (round-robin among
equals), so a client that floods the lane holds at most the workers nobody else
is waiting for, and another client's next task starts at the first free worker.

A client whose task just ended is usually about to send the next one (a planner
asks in a loop).  For ``anticipate_s`` after its task ended, such a client keeps
a worker in reserve: a client that already runs tasks does not take the last
free workers the recently served clients may want back at once.  Without it a
flood would take every worker in the few milliseconds between a planner's answer
and its next request, and the planner would always wait for a flood task to end.
A client with nothing running always takes a free worker.

:class:`Scheduler` is itself an :class:`~worker.execution.base.Executor` (the
service's code submits to it as to a backend), with ``lane`` and ``client`` on
``submit``.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from worker.execution import Executor, OnProgress, OnStart, QueueFull, Task

__all__ = ["BULK", "INTERACTIVE", "Calibration", "Scheduler"]

log = logging.getLogger("reachavoid.scheduler")

INTERACTIVE, BULK = "interactive", "bulk"
_PRIORITY = {INTERACTIVE: 10, BULK: 0}     # for a backend that orders its own queue (Dask)


class Calibration:
    """Per kind of computation (its method and the order of magnitude of its prediction), how the
    workers' measured times compare with the engine's predictions.

    ``scale(kind)`` multiplies a prediction; each observation moves its logarithm a
    fifth of the way to log(measured / predicted), within [1/20, 20].
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._log_scale: dict[str, float] = {}

    def scale(self, method: str) -> float:
        return math.exp(self._log_scale.get(method, 0.0))

    def observe(self, method: str, predicted_s: float, measured_s: float) -> None:
        if predicted_s <= 0.0 or measured_s <= 0.0:
            return
        with self._lock:
            old = self._log_scale.get(method, 0.0)
            new = old + 0.2 * (math.log(measured_s / predicted_s) - old)
            self._log_scale[method] = min(max(new, -3.0), 3.0)

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return {m: math.exp(v) for m, v in self._log_scale.items()}


@dataclass(eq=False)
class _Item:
    """A task waiting in a lane: what to submit, and the scheduler's own task handed to the caller."""

    fn: Callable[..., Any]
    payload: Any
    kwargs: dict[str, Any]
    task: Task
    client: str
    counted: bool = True        # still counted in the scheduler's tasks in flight


@dataclass(eq=False)
class _Lane:
    name: str
    executor: Executor
    slots: int
    busy: int = 0
    queues: dict[str, deque[_Item]] = field(default_factory=dict)
    turn: deque[str] = field(default_factory=deque)     # clients with a queued task, in serving order
    running: dict[str, int] = field(default_factory=dict)   # tasks of each client its workers run now
    ended: dict[str, float] = field(default_factory=dict)   # when each client's last task here ended, oldest first
    wake: threading.Timer | None = None                 # a dispatch when the reserve lapses

    def just_served(self, client: str, now: float, anticipate_s: float) -> None:
        """``client``'s task ended at ``now``; entries older than ``anticipate_s`` go (the caller holds the
        lock), so the map holds only the clients served within the reserve, however many come and go."""
        self.ended.pop(client, None)
        self.ended[client] = now
        while True:
            oldest, at = next(iter(self.ended.items()))
            if now - at < anticipate_s:
                return
            del self.ended[oldest]

    def reserved(self, now: float, anticipate_s: float) -> tuple[int, float]:
        """Clients that had a task end within ``anticipate_s`` and have none running or queued now, and
        when the first of those reserves lapses (the caller holds the lock)."""
        count, lapse = 0, math.inf
        for client, at in list(self.ended.items()):
            if now - at >= anticipate_s:
                del self.ended[client]
            elif client not in self.running and client not in self.queues:
                count += 1
                lapse = min(lapse, at + anticipate_s)
        return count, lapse

    def queued(self) -> int:
        return sum(len(q) for q in self.queues.values())


class Scheduler:
    """Per-lane queues, the fewest-running client first, and no more tasks in a backend than it has free workers.

    ``lanes`` maps a lane to its executor and the number of tasks it may run at once
    (its workers; with one shared Dask cluster both lanes use the same executor, which
    orders its own queue by the tasks' priorities).  ``capacity`` tasks may be queued
    or running in all (past it :class:`QueueFull`).  ``anticipate_s``: how long a client
    whose task ended keeps a worker in reserve (0: never).
    """

    def __init__(self, lanes: dict[str, tuple[Executor, int]], capacity: int, anticipate_s: float = 0.0) -> None:
        self._lanes = {name: _Lane(name, ex, max(1, slots)) for name, (ex, slots) in lanes.items()}
        self.capacity = capacity
        self.anticipate_s = anticipate_s
        self._lock = threading.Lock()
        self._count = 0
        self._ids = itertools.count(1)
        self._inner: dict[str, Task] = {}        # scheduler task id -> the backend's task, once dispatched
        self._closed = False

    # the Executor protocol

    @property
    def workers(self) -> int:
        """Workers of the bulk lane (what a large batch or a reach set is split across)."""
        return self._lanes[BULK].slots if BULK in self._lanes else next(iter(self._lanes.values())).slots

    def _executors(self) -> list[Executor]:
        out: list[Executor] = []
        for lane in self._lanes.values():
            if all(lane.executor is not e for e in out):
                out.append(lane.executor)
        return out

    def start(self) -> None:
        with self._lock:
            self._closed = False
        errors: list[BaseException] = []

        def start(ex: Executor) -> None:
            try:
                ex.start()
            except BaseException as exc:     # re-raised below, in the caller's thread
                errors.append(exc)
        threads = [threading.Thread(target=start, args=(ex,), daemon=True) for ex in self._executors()]
        for t in threads:                    # the pools start side by side (each waits for its workers)
            t.start()
        for t in threads:
            t.join()
        if errors:
            raise errors[0]
        for lane in self._lanes.values():     # a Dask cluster's size is known once connected
            lane.slots = max(1, lane.executor.workers)

    def shutdown(self, grace_s: float = 0.0) -> None:
        with self._lock:
            self._closed = True
            waiting = [item for lane in self._lanes.values() for q in lane.queues.values() for item in q]
            for lane in self._lanes.values():
                if lane.wake is not None:
                    lane.wake.cancel()
        for item in waiting:
            item.task.future.cancel()
        executors = self._executors()
        threads = [threading.Thread(target=ex.shutdown, args=(grace_s,), daemon=True) for ex in executors]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def ready(self) -> bool:
        return not self._closed and all(ex.ready() for ex in self._executors())

    def in_flight(self) -> int:
        """Tasks queued in the lanes or running."""
        return self._count

    def cancel_all(self) -> None:
        with self._lock:
            waiting = [item.task for lane in self._lanes.values() for q in lane.queues.values() for item in q]
            running = list(self._inner.values())
        for task in waiting + running:
            task.future.cancel()
        for ex in self._executors():
            ex.cancel_all()

    def task_pid(self, task_id: str) -> int | None:
        inner = self._inner.get(task_id)
        if inner is None:
            return None
        for ex in self._executors():
            pid = ex.task_pid(inner.id)
            if pid is not None:
                return pid
        return None

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None,
               task_id: str | None = None, on_start: OnStart | None = None,
               on_progress: OnProgress | None = None, deadline_s: float | None = None,
               priority: int = 0, lane: str = INTERACTIVE, client: str = "") -> Task:
        """Queue ``fn(payload)`` in ``lane`` for ``client``; the task is handed to the lane's executor
        when one of its workers is free and ``client``'s turn comes."""
        task = Task(task_id or f"sched-{next(self._ids)}")
        kwargs = {"timeout": timeout, "task_id": task.id, "on_start": on_start, "on_progress": on_progress,
                  "deadline_s": deadline_s, "priority": _PRIORITY.get(lane, 0) + priority}
        item = _Item(fn, payload, kwargs, task, client)
        the_lane = self._lanes.get(lane) or self._lanes[BULK]
        with self._lock:
            if self._closed:
                raise RuntimeError("the executor is not running")
            if self._count >= self.capacity:
                raise QueueFull(self.capacity)
            self._count += 1
            queue = the_lane.queues.setdefault(client, deque())
            if not queue:
                the_lane.turn.append(client)
            queue.append(item)
        task.future.add_done_callback(lambda f: self._ended(the_lane, item) if f.cancelled() else None)
        self._dispatch(the_lane)
        return task

    # internals

    def _next(self, lane: _Lane) -> _Item | None:
        """The next task of the lane (the caller holds the lock): from the waiting client with the fewest
        tasks running in the lane, the first in serving order among those, which then goes to the back;
        none for a client already running tasks while the free workers are all reserved."""
        while lane.turn and lane.busy < lane.slots:
            fewest = min(lane.running.get(c, 0) for c in lane.turn)
            if fewest and lane.ended and not self._spare(lane):
                return None
            client = next(c for c in lane.turn if lane.running.get(c, 0) == fewest)
            lane.turn.remove(client)
            queue = lane.queues.get(client)
            if not queue:
                lane.queues.pop(client, None)
                continue
            item = queue.popleft()
            if queue:
                lane.turn.append(client)
            else:
                del lane.queues[client]
            if item.task.future.done():         # cancelled while it waited
                continue
            lane.busy += 1
            lane.running[client] = lane.running.get(client, 0) + 1
            return item
        return None

    def _spare(self, lane: _Lane) -> bool:
        """Whether a free worker of the lane is beyond the reserve of its recently served clients; if not,
        a dispatch is due when the first reserve lapses (the caller holds the lock)."""
        reserved, lapse = lane.reserved(time.monotonic(), self.anticipate_s)
        if lane.slots - lane.busy > reserved:
            return True
        if lane.wake is None and not self._closed:
            lane.wake = threading.Timer(max(0.0, lapse - time.monotonic()), self._lapsed, (lane,))
            lane.wake.daemon = True
            lane.wake.start()
        return False

    def _lapsed(self, lane: _Lane) -> None:
        with self._lock:
            lane.wake = None
        self._dispatch(lane)

    def _dispatch(self, lane: _Lane) -> None:
        """Hand the lane's executor tasks while it has free workers."""
        while True:
            with self._lock:
                item = self._next(lane)
            if item is None:
                return
            try:
                inner = lane.executor.submit(item.fn, item.payload, **item.kwargs)
            except BaseException as exc:      # a full or stopped backend: the task fails, the lane goes on
                with self._lock:
                    _leave(lane, item.client)
                self._finish(item)
                if not item.task.future.done():
                    item.task.future.set_exception(exc)
                continue
            item.task.inner = inner
            with self._lock:
                self._inner[item.task.id] = inner
            self._watch(lane, item, inner)

    def _watch(self, lane: _Lane, item: _Item, inner: Task) -> None:
        """Tie the backend's task to the scheduler's: cancel through, outcome back, the worker's release."""
        item.task.future.add_done_callback(lambda f: inner.cancel() if f.cancelled() else None)
        inner.future.add_done_callback(lambda f: _relay(f, item.task))
        inner.freed.add_done_callback(lambda _f: self._freed(lane, item))

    def _freed(self, lane: _Lane, item: _Item) -> None:
        """A worker of the lane is free again (the task ended, or a cancelled one stopped)."""
        with self._lock:
            _leave(lane, item.client)
            self._inner.pop(item.task.id, None)
            if self.anticipate_s > 0 and lane.slots > 1:
                lane.just_served(item.client, time.monotonic(), self.anticipate_s)
        self._finish(item)
        self._dispatch(lane)

    def _ended(self, lane: _Lane, item: _Item) -> None:
        """The caller cancelled the task: one still queued leaves its queue now."""
        with self._lock:
            queue = lane.queues.get(item.client)
            if queue is None or item not in queue:
                return
            queue.remove(item)
        self._finish(item)

    def _finish(self, item: _Item) -> None:
        with self._lock:
            if item.counted:
                item.counted = False
                self._count -= 1
        item.task.free()

    def lanes(self) -> dict[str, dict[str, int]]:
        """Per lane: tasks running and queued, and the clients waiting (for /metrics)."""
        with self._lock:
            return {name: {"running": lane.busy, "queued": lane.queued(), "clients": len(lane.queues)}
                    for name, lane in self._lanes.items()}


def _leave(lane: _Lane, client: str) -> None:
    """A task of ``client`` no longer holds a worker of ``lane`` (the caller holds the lock)."""
    lane.busy -= 1
    left = lane.running.pop(client, 1) - 1
    if left:
        lane.running[client] = left


def _relay(inner: Future[Any], task: Task) -> None:
    """The backend's outcome onto the scheduler's task (unless the caller cancelled it meanwhile)."""
    outer = task.future
    if outer.done():
        return
    try:
        if inner.cancelled():
            outer.cancel()
        elif (exc := inner.exception()) is not None:
            outer.set_exception(exc)
        else:
            outer.set_result(inner.result())
    except Exception:     # cancelled between the check and the set
        pass
