"""Cores a computation may borrow while the other workers are idle.

The service runs one worker process per core, each computation on one thread.  When a query
arrives at a quiet service the other cores sit idle while it runs; the execution layer (the local
pool) reports how many of its other workers are idle (:func:`lend`), and a large enough array
computation is then split over a helper thread (:func:`split`).  The split is by rows of
independent results, so the answer is the same bit for bit whether it was split or not.  A task
that starts on another worker meanwhile shares its core with the helper for the rest of that one
computation (the certificate looks again at every piece of its final set: at most half a piece,
about 10 ms, and a millisecond or two for the double integrator); under load no worker is idle and
nothing is split.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["idle", "lend", "split"]


def _none() -> int:
    return 0


_idle: Callable[[], int] = _none
_helper: ThreadPoolExecutor | None = None
_lock = threading.Lock()


def lend(idle_workers: Callable[[], int]) -> None:
    """Set how this process learns the number of other workers that are idle (the pool's worker setup)."""
    global _idle
    _idle = idle_workers


def idle() -> int:
    """How many other workers are idle now (0 outside a pool's worker)."""
    return _idle()


def _pool() -> ThreadPoolExecutor:
    global _helper
    with _lock:
        if _helper is None:
            _helper = ThreadPoolExecutor(1, thread_name_prefix="borrowed-core")
        return _helper


def split(fn: Callable[[int, int], np.ndarray], rows: int, min_rows: int) -> np.ndarray:
    """``fn(0, rows)``, computed as ``fn(0, h)`` here and ``fn(h, rows)`` on a helper thread when another
    worker is idle and ``rows >= min_rows`` (``fn`` must release the GIL: a ``nogil`` compiled kernel)."""
    if rows < min_rows or idle() < 1:
        return fn(0, rows)
    half = rows // 2
    other = _pool().submit(fn, half, rows)
    first = fn(0, half)
    return np.concatenate([first, other.result()])
