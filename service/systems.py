"""Registered systems: ``POST /v1/systems`` stores a system once; requests then name it by id.

Ids are content hashes (``sys_`` + 24 hex digits of the SHA-256 of the system's canonical JSON), so
registering the same system twice gives the same id.  Kept in the service's SQLite file.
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

    def put(self, system: SystemSpec) -> str:
        """Store ``system`` (idempotent); its id."""
        body = system.model_dump_json()
        system_id = "sys_" + hashlib.sha256(body.encode()).hexdigest()[:24]
        with self._lock:
            self._db.execute("INSERT OR IGNORE INTO systems (id, created_at, body) VALUES (?, ?, ?)",
                             (system_id, time.time(), body))
        return system_id

    def get(self, system_id: str) -> SystemSpec | None:
        with self._lock:
            row = self._db.execute("SELECT body FROM systems WHERE id = ?", (system_id,)).fetchone()
        return None if row is None else SystemSpec.model_validate_json(row[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
