"""Registered systems: ``POST /v1/systems`` stores a system once; requests then name it by id.

Ids are content hashes (``sys_`` + 24 hex digits of the SHA-256 of the system's canonical JSON), so
registering the same system twice gives the same id.  Kept in the service's SQLite file for
``system_retention_s`` after registration, at most ``max_systems`` of them; ``DELETE`` forgets one.
"""

from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path

from .db import open_db
from .models import SystemSpec

__all__ = ["SystemStore"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS systems (
    id         TEXT PRIMARY KEY,
    created_at REAL NOT NULL,
    body       TEXT NOT NULL
)
"""


class SystemStore:
    """The SQLite table of registered systems; safe to use from several threads."""

    def __init__(self, path: Path) -> None:
        self._lock = threading.Lock()
        self._db = open_db(path)
        self._db.execute(_SCHEMA)

    def put(self, system: SystemSpec, retention_s: float = float("inf"), limit: int | None = None) -> str | None:
        """Store ``system`` (idempotent); its id, or None when ``limit`` systems are already stored.

        Systems registered more than ``retention_s`` ago are deleted first.
        """
        body = system.model_dump_json()
        system_id = "sys_" + hashlib.sha256(body.encode()).hexdigest()[:24]
        with self._lock:
            if retention_s != float("inf"):
                self._db.execute("DELETE FROM systems WHERE created_at < ?", (time.time() - retention_s,))
            known = self._db.execute("SELECT 1 FROM systems WHERE id = ?", (system_id,)).fetchone()
            if known is None and limit is not None and \
                    self._db.execute("SELECT COUNT(*) FROM systems").fetchone()[0] >= limit:
                return None
            self._db.execute("INSERT OR IGNORE INTO systems (id, created_at, body) VALUES (?, ?, ?)",
                             (system_id, time.time(), body))
        return system_id

    def delete(self, system_id: str) -> bool:
        """Forget a system; whether it was stored."""
        with self._lock:
            return self._db.execute("DELETE FROM systems WHERE id = ?", (system_id,)).rowcount > 0

    def get(self, system_id: str) -> SystemSpec | None:
        with self._lock:
            row = self._db.execute("SELECT body FROM systems WHERE id = ?", (system_id,)).fetchone()
        return None if row is None else SystemSpec.model_validate_json(row[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
