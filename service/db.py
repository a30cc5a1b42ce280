"""The service's SQLite file (``<data-dir>/jobs.sqlite3``): jobs and registered systems."""

from __future__ import annotations

import sqlite3
from pathlib import Path

__all__ = ["StoreUnusable", "check_db", "open_db"]


class StoreUnusable(Exception):
    """The job store cannot be opened; the message names the file and what to do."""


def open_db(path: Path) -> sqlite3.Connection:
    """A connection usable from several threads (callers serialize): autocommit, WAL, every commit synced.

    :class:`StoreUnusable` when the data directory or the file cannot be used.
    """
    if path.parent.exists() and not path.parent.is_dir():
        raise StoreUnusable(f"the data dir {path.parent} is a file, not a directory: pass --data-dir a directory "
                            "(it is created if missing)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        db = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
    except (OSError, sqlite3.Error) as exc:
        raise StoreUnusable(f"cannot open the job store {path}: {_reason(exc)}; check the path and its "
                            "permissions, or pass another --data-dir") from None
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
        db.execute("PRAGMA busy_timeout=5000")
    except sqlite3.Error as exc:
        db.close()
        raise _unusable(path, exc) from None
    return db


def check_db(path: Path) -> None:
    """Open the store and check its pages (``PRAGMA quick_check``) once, at startup:
    :class:`StoreUnusable` for a file that is not a database, a damaged one, or a path that cannot be used."""
    db = open_db(path)
    try:
        row = db.execute("PRAGMA quick_check(1)").fetchone()
        if row is None or row[0] != "ok":
            raise StoreUnusable(f"the job store {path} is damaged ({row[0] if row else 'no answer'}): move it "
                                "away (its jobs are lost) or pass another --data-dir, then start again")
    except sqlite3.Error as exc:
        raise _unusable(path, exc) from None
    finally:
        db.close()


def _unusable(path: Path, exc: BaseException) -> StoreUnusable:
    return StoreUnusable(f"the job store {path} is not a usable SQLite database ({_reason(exc)}): move it away "
                         "(its jobs are lost) or pass another --data-dir, then start again")


def _reason(exc: BaseException) -> str:
    return exc.strerror or str(exc) if isinstance(exc, OSError) else str(exc)
