"""The running task's stop: its deadline and a cancel flag the service sets from outside the process.

Every loop of the engine that can run long asks :func:`past` (with the loop's own
deadline, a ``time.perf_counter()`` value) between chunks of work; loops with no
anytime answer raise :func:`stopped` then.  Both also see

- the task's deadline, set by the worker's task wrapper with :func:`begin`
  (``time_limit_s`` plus a small allowance, from the start of the run): a loop
  that has no deadline of its own (a Monte Carlo check, the hull) still stops;
- the task's cancel flag: a callable the wrapper installs, reading one byte of
  shared memory the service writes (:class:`worker.execution.pool.PoolExecutor`)
  or a Dask event.  A cancelled task returns quickly (whatever it returns is
  dropped) and the worker process lives on with its caches.

The state is per thread (a Dask worker runs several tasks in one process).  Outside
a task (in-process solves, tests) there is no flag and no task deadline.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from ..model.problem import TimeLimitExceeded

__all__ = ["Cancelled", "begin", "cancelled", "end", "left", "past", "stopped"]


class Cancelled(Exception):
    """The service asked this task to stop (a cancelled job, an abandoned request)."""

    def __init__(self, message: str = "the computation was cancelled") -> None:
        super().__init__(message)


class _State(threading.local):
    deadline = math.inf
    flag: Callable[[], bool] | None = None


_state = _State()


def begin(limit_s: float | None, flag: Callable[[], bool] | None = None) -> None:
    """The current thread starts a task: stop ``limit_s`` seconds from now (None: no deadline), or when
    ``flag()`` turns true."""
    _state.deadline = math.inf if limit_s is None else time.perf_counter() + limit_s
    _state.flag = flag


def end() -> None:
    """The task is over: no deadline, no flag."""
    _state.deadline = math.inf
    _state.flag = None


def cancelled() -> bool:
    """Whether the service asked the current task to stop."""
    flag = _state.flag
    return flag is not None and flag()


def past(deadline: float = math.inf) -> bool:
    """Whether to stop now: past ``deadline`` or the task's deadline, or cancelled."""
    now = time.perf_counter()
    return now > deadline or now > _state.deadline or cancelled()


def left(deadline: float = math.inf) -> float:
    """Seconds until the earlier of ``deadline`` and the task's deadline (0 when cancelled)."""
    return 0.0 if cancelled() else max(min(deadline, _state.deadline) - time.perf_counter(), 0.0)


def stopped(what: str) -> Exception:
    """What a loop with no anytime answer raises once :func:`past` said stop: :class:`Cancelled`, else
    :class:`TimeLimitExceeded` with ``what`` (how far it got)."""
    return Cancelled() if cancelled() else TimeLimitExceeded(what)
