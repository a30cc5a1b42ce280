"""The service's SQLite file (``<data-dir>/jobs.sqlite3``): jobs and registered systems."""

from __future__ import annotations

import sqlite3
from pathlib import Path

__all__ = ["open_db"]


def open_db(path: Path) -> sqlite3.Connection:
    """A connection usable from several threads (callers serialize): autocommit, WAL, every commit synced."""
    path.parent.mkdir(parents=True, exist_ok=True)
    db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    db.execute("PRAGMA busy_timeout=5000")
    return db
