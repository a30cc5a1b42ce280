"""The worker's one cache: least-recently-used entries bounded in bytes, safe across threads.

Everything a worker keeps between queries lives here (per-problem
precomputations, RQMC point sets, sampled trajectories, DP solutions), under
keys whose first element names the kind (``("precompute", key)``,
``("points", ...)``, ...).  The bound is in bytes, not entries, so a few large
problems cannot pile up: inserting evicts least-recently-used entries until the
total fits, and an entry larger than the whole bound is never kept (the caller
still gets its value).  :func:`make_room` evicts ahead of a computation whose
working set is known (the service sends its estimate with each request).
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

import numpy as np

from ..model.options import DEFAULT_MEMORY_MB

__all__ = ["ByteCache", "CACHE", "DEFAULT_MAX_BYTES", "nbytes"]

T = TypeVar("T")

DEFAULT_MAX_BYTES = int(DEFAULT_MEMORY_MB * 2**20)
"""The bound until the service configures it (``worker_memory_mb``): the engine's default memory budget."""


def nbytes(value: Any) -> int:
    """Bytes held by the numpy arrays in ``value`` (dataclasses, dicts, lists and tuples walked)."""
    if isinstance(value, np.ndarray):
        return int(value.nbytes)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(nbytes(getattr(value, f.name)) for f in dataclasses.fields(value))
    if isinstance(value, dict):
        return sum(nbytes(v) for v in value.values())
    if isinstance(value, list | tuple):
        return sum(nbytes(v) for v in value)
    return 0


class ByteCache:
    """An LRU map bounded by the sum of its entries' sizes (``max_bytes``)."""

    def __init__(self, max_bytes: int = DEFAULT_MAX_BYTES) -> None:
        self._lock = threading.Lock()
        self._entries: OrderedDict[Hashable, tuple[Any, int]] = OrderedDict()
        self._bytes = 0
        self.max_bytes = max_bytes

    @property
    def bytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._entries)

    def get(self, key: Hashable) -> Any | None:
        with self._lock:
            item = self._entries.get(key)
            if item is None:
                return None
            self._entries.move_to_end(key)
            return item[0]

    def put(self, key: Hashable, value: Any, size: int | None = None) -> bool:
        """Keep ``value`` (``size`` bytes, measured by :func:`nbytes` if None); False if it is too large."""
        size = nbytes(value) if size is None else int(size)
        with self._lock:
            self._drop(key)
            if size > self.max_bytes:
                return False
            self._entries[key] = (value, size)
            self._bytes += size
            self._evict(self.max_bytes)
        return True

    def get_or_build(self, key: Hashable, build: Callable[[], T],
                     size: Callable[[T], int] | None = None) -> tuple[T, bool]:
        """``(value, hit)``: the cached value, or ``build()`` kept if it fits (two threads may both build)."""
        value = self.get(key)
        if value is not None:
            return value, True
        value = build()
        self.put(key, value, None if size is None else size(value))
        return value, False

    def resize(self, key: Hashable, size: int) -> None:
        """Record that an entry grew (data derived from it later); dropped if it no longer fits."""
        with self._lock:
            item = self._entries.get(key)
            if item is None:
                return
            self._bytes += size - item[1]
            self._entries[key] = (item[0], size)
            if size > self.max_bytes:
                self._drop(key)
            self._evict(self.max_bytes)

    def size_of(self, key: Hashable) -> int:
        """The bytes an entry counts for (0 if absent); it becomes the most recently used."""
        with self._lock:
            item = self._entries.get(key)
            if item is None:
                return 0
            self._entries.move_to_end(key)
            return item[1]

    def configure(self, max_bytes: int) -> None:
        """A new bound (evicting down to it)."""
        with self._lock:
            self.max_bytes = max(0, int(max_bytes))
            self._evict(self.max_bytes)

    def make_room(self, working_bytes: int) -> None:
        """Evict until ``working_bytes`` more would fit within the bound (before a large computation)."""
        with self._lock:
            self._evict(max(0, self.max_bytes - int(working_bytes)))

    def clear(self, kind: str | None = None) -> None:
        """Forget every entry, or only those whose key starts with ``kind``."""
        with self._lock:
            for key in [k for k in self._entries if kind is None or (isinstance(k, tuple) and k[:1] == (kind,))]:
                self._drop(key)

    def _drop(self, key: Hashable) -> None:
        item = self._entries.pop(key, None)
        if item is not None:
            self._bytes -= item[1]

    def _evict(self, limit: int) -> None:
        while self._entries and self._bytes > limit:
            _, (_, size) = self._entries.popitem(last=False)
            self._bytes -= size


CACHE = ByteCache()
"""This process's cache, shared by every engine module."""
