"""The one wrapper every task kind runs in: the per-task setup of a worker process, in one place.

:func:`running` bounds the worker's cache by the task's memory budget (``options.memory_mb``, the
service's ``worker_memory_mb``) and evicts ahead of the task's estimated working set, limits BLAS
to one thread, and starts the task's clock (``deadline``).  A cooperative cancel flag, or the
lane a task runs in, is installed here too: every task passes through this one place.
"""

from __future__ import annotations

import os
import time
from collections.abc import Hashable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from ..engine.model.options import Options
from ..engine.support.cache import CACHE
from ..engine.support.sizes import Need
from ..execution.threads import limit_blas_threads
from .payloads import WorkerInfo

__all__ = ["TaskContext", "left_until", "running"]

_BLAS: Any = None        # this process's threadpoolctl limits (kept alive; set once)


@dataclass(frozen=True)
class TaskContext:
    """What a running task knows of its run: when it started and by when it must be done."""

    started_at: float        # time.time()
    deadline: float          # time.perf_counter() past which the task should stop

    @property
    def worker(self) -> WorkerInfo:
        return WorkerInfo(os.getpid(), self.started_at)

    def left(self) -> float:
        """Seconds left before the deadline (at least 1 ms: a step always gets a chance to end cleanly)."""
        return max(self.deadline - time.perf_counter(), 1e-3)


def left_until(seconds: float, deadline_at: float | None) -> float:
    """``seconds``, cut to what is left until ``deadline_at`` (a ``time.time()`` the service sets on the parts
    of a split computation, which may start late in their lane; at least 1 ms)."""
    return seconds if deadline_at is None else max(min(seconds, deadline_at - time.time()), 1e-3)


@contextmanager
def running(options: Options, seconds: float, working: Sequence[Need] = (),
            keep: Hashable | None = None) -> Iterator[TaskContext]:
    """The setup of one task of any kind, then the task (the ``with`` body).

    ``working``: the task's estimated working memory (the method's ``memory`` estimate); room is made
    for it in the cache, except for the entry ``keep`` that the task will reuse (its precomputation).
    """
    global _BLAS
    if _BLAS is None:
        _BLAS = limit_blas_threads()
    CACHE.configure(int(options.memory_mb * 2**20))
    CACHE.make_room(sum(nd.bytes for nd in working) - (CACHE.size_of(keep) if keep is not None else 0))
    yield TaskContext(time.time(), time.perf_counter() + seconds)
