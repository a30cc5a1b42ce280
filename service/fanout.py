"""Work spread over several executor tasks: a large x0 batch in parts, and a reach set's rays.

Both are a :class:`Composite` task: its future ends like a single task's (an answer of
:mod:`worker.tasks.payloads`, or an exception), ``cancel()`` cancels every part, and
progress is the fraction of the parts' work done.  The steps run in a thread of their
own (blocking waits on the parts' futures), never on the event loop; the numerics stay
in the workers (:mod:`worker.tasks`).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, CancelledError, Future, wait
from dataclasses import dataclass
from typing import Any

from worker.execution import OnProgress, OnStart, QueueFull, Task, TaskTimeout, WorkerDied
from worker.tasks import query
from worker.tasks import reach as reach_tasks
from worker.tasks.payloads import Anchored, Answer, Finish, Query, Rays, RaysDone, Reach, ReachAnswer, WorkerInfo
from worker.tasks.payloads import Task as Payload

from .scheduler import Scheduler

__all__ = ["Composite", "split_batch", "reach_set", "SPLIT_MIN"]

log = logging.getLogger("reachavoid.fanout")

SPLIT_MIN = 64           # batches of at least this many initial states are split across the workers
_RETRY_S = 0.05          # wait between attempts to queue a part while the queue is full
_SETTLE_S = 0.75         # how long past the deadline rays may take to return on their own (then: told to stop)


@dataclass(frozen=True)
class Route:
    """Where and how the tasks of one request run: its lane and client, and the slack on its time limit."""

    grace_s: float          # the hard timeout: seconds + this (the worker is killed)
    allowance_s: float      # the engine's own deadline: seconds + this (cooperative)
    lane: str
    client: str

    def limits(self, seconds: float) -> dict[str, Any]:
        """The scheduler's keywords for a task that may run ``seconds``."""
        return {"timeout": seconds + self.grace_s, "deadline_s": seconds + self.allowance_s, "lane": self.lane,
                "client": self.client}


class Composite(Task):
    """A task made of executor tasks (its ``parts``); cancelling it cancels them."""

    def __init__(self, task_id: str) -> None:
        super().__init__(task_id)
        self.parts: list[Task] = []
        self._lock = threading.Lock()
        self.future.add_done_callback(lambda f: self._cancel_parts() if f.cancelled() else None)

    def add(self, part: Task) -> Task:
        with self._lock:
            self.parts.append(part)
        if self.future.cancelled():
            part.cancel()
        return part

    def _cancel_parts(self) -> None:
        with self._lock:
            parts = list(self.parts)
        for p in parts:
            p.cancel()

    def settle(self, result: Any = None, error: BaseException | None = None) -> None:
        """End the composite (no-op if it was cancelled meanwhile); cancel what still runs."""
        if not self.future.done():
            try:
                if error is not None:
                    self.future.set_exception(error)
                else:
                    self.future.set_result(result)
            except Exception:   # cancelled between the check and the set
                pass
        self._cancel_parts()


class _Runner:
    """Submits parts for one composite in its route (lane, client, slack on each part's time limit)."""

    def __init__(self, executor: Scheduler, route: Route, composite: Composite,
                 on_start: OnStart | None, on_progress: OnProgress | None) -> None:
        self.executor, self.route, self.composite = executor, route, composite
        self.on_start, self.on_progress = on_start, on_progress
        self._started = False
        self._lock = threading.Lock()
        self._done: dict[int, float] = {}
        self._weights: dict[int, float] = {}

    def _start(self, pid: int) -> None:
        with self._lock:
            first, self._started = not self._started, True
        if first and self.on_start is not None:
            self.on_start(pid)

    def _progress(self, key: int, fraction: float) -> None:
        with self._lock:
            self._done[key] = fraction
            total = sum(self._weights.values()) or 1.0
            done = sum(self._weights.get(k, 0.0) * f for k, f in self._done.items()) / total
        if self.on_progress is not None:
            self.on_progress(done)

    def expect(self, weights: dict[int, float]) -> None:
        """The parts to come and their shares of the work (for the progress fraction)."""
        with self._lock:
            self._weights.update(weights)

    def submit(self, fn: Callable[..., Any], payload: Payload, key: int, weight: float,
               deadline: float | None = None, first: bool = False) -> Task:
        """Queue one part (retrying while the queue is full, until ``deadline``; ``first``: raise QueueFull)."""
        with self._lock:
            self._weights[key] = weight
        report = self.on_start is not None or self.on_progress is not None
        while True:
            try:
                task = self.executor.submit(
                    fn, payload, task_id=f"{self.composite.id}-{key}",
                    on_start=self._start if report else None,
                    on_progress=(lambda f: self._progress(key, f)) if report else None,
                    **self.route.limits(payload.seconds))
                return self.composite.add(task)
            except QueueFull:
                if first or (deadline is not None and time.time() > deadline) or self.composite.future.done():
                    raise
                time.sleep(_RETRY_S)

    def finished(self, key: int) -> None:
        self._progress(key, 1.0)


def _thread(target: Callable[[], None], composite: Composite) -> None:
    def run() -> None:
        try:
            target()
        except BaseException as exc:   # any failure of the steps ends the composite, never the thread silently
            composite.settle(error=exc)
    threading.Thread(target=run, name=f"fanout-{composite.id}", daemon=True).start()


# --- a large batch ---------------------------------------------------------------------------------


def split_batch(executor: Scheduler, route: Route, payload: Query, task_id: str,
                on_start: OnStart | None = None, on_progress: OnProgress | None = None) -> Composite:
    """``payload``'s x0 batch in one part per worker (contiguous, so the results stay in order)."""
    x0s = payload.x0
    payload = dataclasses.replace(payload, deadline_at=time.time() + payload.seconds)    # parts may start late
    parts = min(executor.workers, len(x0s))
    bounds = [round(i * len(x0s) / parts) for i in range(parts + 1)]
    composite = Composite(task_id)
    runner = _Runner(executor, route, composite, on_start, on_progress)
    spans = list(zip(bounds, bounds[1:], strict=False))
    runner.expect({i: float(b - a) for i, (a, b) in enumerate(spans)})
    # the first part is queued now (a full queue is the caller's 503), the others from the thread
    tasks = [runner.submit(query.solve_query, dataclasses.replace(payload, x0=x0s[:spans[0][1]]), 0, spans[0][1],
                           first=True)]

    def join() -> None:
        tasks.extend(runner.submit(query.solve_query, dataclasses.replace(payload, x0=x0s[a:b]), i, b - a)
                     for i, (a, b) in enumerate(spans) if i > 0)
        raws = []
        for i, t in enumerate(tasks):
            raws.append(t.future.result())       # the first failure fails the whole batch
            runner.finished(i)
        composite.settle(_merge(raws))

    _thread(join, composite)
    return composite


def _merge(raws: list[Answer]) -> Answer:
    """One answer from the parts': results in order, the slowest part's times, a hit only if all hit."""
    first = raws[0].body
    timing = {k: max(r.body["timing"][k] for r in raws) for k in first["timing"]}
    hit = all(r.cache_hit for r in raws)
    body = {**first, "results": [x for r in raws for x in r.body["results"]], "timing": timing,
            "cache": {"hit": hit, "key": first["cache"]["key"]}}
    worker = WorkerInfo(raws[0].worker.pid, min(r.worker.started_at for r in raws), parts=len(raws))
    return Answer(body, worker, hit)


# --- a reach set ----------------------------------------------------------------------------------


def reach_set(executor: Scheduler, route: Route, payload: Reach, task_id: str,
              on_start: OnStart | None = None, on_progress: OnProgress | None = None) -> Composite:
    """Anchor (one task), the rays (one task per group, on all workers), the hull (one task).

    At the reach set's time limit (``payload.seconds``) the rays still running are cancelled and the hull of the
    vertices found so far is returned with status ``time_limit`` (each vertex is certified
    on its own, so the smaller hull still holds).  A ray part whose worker died or outran
    its timeout contributes no vertex; any other failure fails the reach set.  The hull gets the
    reach set's own time limit again (it runs after the rays, on the vertices they found).
    """
    composite = Composite(task_id)
    runner = _Runner(executor, route, composite, on_start, on_progress)
    submitted = time.time()
    deadline = submitted + payload.seconds
    first = runner.submit(reach_tasks.start, payload, -1, 0.0, first=True)

    def steps() -> None:
        begun: Anchored | ReachAnswer = first.future.result()
        if isinstance(begun, ReachAnswer):        # nothing reaches the threshold: the empty set
            composite.settle(begun)
            return
        D = begun.directions
        K = len(D)
        n = min(K, 4 * max(executor.workers, 1))       # strided groups: each spans the circle of directions
        groups = [list(range(g, K, n)) for g in range(n)]
        runner.expect({gi: float(len(rays)) for gi, rays in enumerate(groups)})
        t_rays = time.time()
        left = max(deadline - t_rays, 1e-3)
        tasks: dict[Future[Any], tuple[int, list[int]]] = {}
        for gi, rays in enumerate(groups):
            t = runner.submit(reach_tasks.rays, Rays(payload, begun.anchor, D, rays, left, deadline), gi,
                              float(len(rays)), deadline)
            tasks[t.future] = (gi, rays)
        found: dict[int, dict[str, Any]] = {}
        timed_out = False
        cpu = 0.0
        pending = set(tasks)
        while pending:
            # the rays stop themselves at the deadline (a final certificate may take a little longer);
            # parts still running past it are cancelled (told to stop; their workers live on)
            done, pending = wait(pending, timeout=max(deadline + _SETTLE_S - time.time(), 0.0),
                                 return_when=FIRST_COMPLETED)
            if not done:            # past the deadline: keep what is there
                timed_out = True
                for f in pending:
                    f.cancel()
                break
            for f in done:
                gi, rays = tasks[f]
                runner.finished(gi)
                try:
                    part: RaysDone = f.result()
                    vertices, cpu = part.vertices, cpu + part.cpu_s
                except (WorkerDied, TaskTimeout, CancelledError) as exc:
                    log.warning("reach set %s: rays %s gave no vertex (%s)", composite.id, rays, exc)
                    timed_out = timed_out or not isinstance(exc, WorkerDied)
                    continue
                found.update({i: v for i, v in zip(rays, vertices, strict=True) if v is not None})
                timed_out = timed_out or None in vertices and time.time() > deadline
        timing = {**begun.timing, "rays_s": time.time() - t_rays, "rays_cpu_s": cpu}
        hull = Finish(payload, begun.anchor, D, [found[i] for i in sorted(found)], timed_out, timing, payload.seconds)
        last = runner.submit(reach_tasks.finish, hull, -2, 0.0, deadline=None)
        answer: ReachAnswer = last.future.result()
        composite.settle(ReachAnswer(answer.body, begun.worker))

    _thread(steps, composite)
    return composite
