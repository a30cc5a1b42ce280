"""Jobs: long computations run in the background, persisted in SQLite (``<data-dir>/jobs.sqlite3``).

A job is written (and committed with ``synchronous=FULL``) before its 202 is sent,
so an accepted job is never lost.  Statuses::

    queued -> running -> succeeded | failed
    queued | running  -> cancelled      (DELETE /v1/jobs/{id})
    queued | running  -> interrupted    (the service stopped before it finished;
                                         set at shutdown, or at the next start after a crash)

Finished jobs are kept ``job_retention_s`` and at most ``max_jobs`` jobs are stored (the oldest
finished ones are deleted first; when all are unfinished a new job gets 503).

When an outcome cannot be written (a full disk, a file-size limit) it is tried once more, then the
job is recorded ``failed`` with a ``store_error`` (a few bytes, which may fit where a large result did
not); if even that fails, the failed outcome is kept in memory and served from there, and the job no
longer counts against ``max_jobs``.  Until a write succeeds again ``/readyz`` reports the store
``degraded``; a job that cannot be stored at all is refused with 503.

A result is stored as its JSON compressed with zlib (a DP value function's digits shrink about 3x)
and served by splicing that JSON into the job's, never decoded: ``GET /v1/jobs/{id}`` of a large
result costs a decompression, not a parse and a re-encoding with its Python objects.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
import uuid
import zlib
from collections.abc import Callable
from concurrent.futures import Future
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from worker.execution import Task
from worker.tasks.payloads import Query, Reach

from .compute import Compute
from .db import open_db
from .errors import ApiError
from .logs import request_id

__all__ = ["JobManager", "JobStore", "iso"]

log = logging.getLogger("reachavoid.jobs")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id          TEXT PRIMARY KEY,
    status      TEXT NOT NULL,
    progress    REAL NOT NULL DEFAULT 0,
    method      TEXT NOT NULL,
    kind        TEXT NOT NULL DEFAULT 'underapprox',
    request_id  TEXT,
    created_at  REAL NOT NULL,
    started_at  REAL,
    finished_at REAL,
    result      TEXT,
    error       TEXT
)
"""
_EVICTED = "CREATE TABLE IF NOT EXISTS evicted (id TEXT PRIMARY KEY, evicted_at REAL NOT NULL)"
"""Ids of the jobs :meth:`JobStore.prune` deleted and when (as many as jobs are kept, as long), so that a
404 can say the job existed."""
_UNFINISHED = "('queued', 'running')"


def iso(t: float | None) -> str | None:
    return None if t is None else datetime.fromtimestamp(t, UTC).isoformat(timespec="milliseconds")


def _compress(result: dict[str, Any]) -> bytes:
    text = json.dumps(result, allow_nan=False, separators=(",", ":"))
    return zlib.compress(text.encode(), 1)      # level 1: 5x faster than 6, 10% larger


def _json(stored: bytes | str | None) -> bytes:
    """A stored result or error as JSON: compressed (bytes), text (errors; results of a store from before)."""
    if stored is None:
        return b"null"
    return zlib.decompress(stored) if isinstance(stored, bytes) else stored.encode()


class JobStore:
    """The SQLite table of jobs; safe to use from several threads."""

    def __init__(self, path: Path) -> None:
        self._lock = threading.Lock()
        self._db = open_db(path)
        self._db.execute(_SCHEMA)
        self._db.execute("CREATE INDEX IF NOT EXISTS jobs_finished ON jobs (finished_at)")
        self._db.execute(_EVICTED)
        self._db.execute("CREATE INDEX IF NOT EXISTS evicted_at ON evicted (evicted_at)")
        if "kind" not in {row[1] for row in self._db.execute("PRAGMA table_info(jobs)")}:   # a store from before
            self._db.execute("ALTER TABLE jobs ADD COLUMN kind TEXT NOT NULL DEFAULT 'underapprox'")

    def _exec(self, sql: str, args: tuple[Any, ...] = ()) -> sqlite3.Cursor:
        with self._lock:
            return self._db.execute(sql, args)

    def create(self, job_id: str, method: str, rid: str | None, kind: str = "underapprox") -> None:
        self._exec("INSERT INTO jobs (id, status, method, kind, request_id, created_at) "
                   "VALUES (?, 'queued', ?, ?, ?, ?)", (job_id, method, kind, rid, time.time()))

    def delete(self, job_id: str) -> None:
        self._exec("DELETE FROM jobs WHERE id = ?", (job_id,))

    def start(self, job_id: str) -> None:
        self._exec("UPDATE jobs SET status = 'running', started_at = ? WHERE id = ? AND status = 'queued'",
                   (time.time(), job_id))

    def progress(self, job_id: str, fraction: float) -> None:
        self._exec("UPDATE jobs SET progress = ? WHERE id = ? AND status = 'running'", (fraction, job_id))

    def finish(self, job_id: str, status: str, result: dict[str, Any] | None = None,
               error: dict[str, Any] | None = None,
               started_at: float | None = None) -> bool:
        """Record the outcome of an unfinished job; False if it had already finished."""
        cur = self._exec(
            f"UPDATE jobs SET status = ?, finished_at = ?, result = ?, error = ?, "
            f"started_at = COALESCE(started_at, ?), "
            f"progress = CASE WHEN ? = 'succeeded' THEN 1 ELSE progress END "
            f"WHERE id = ? AND status IN {_UNFINISHED}",
            (status, time.time(), None if result is None else _compress(result),
             None if error is None else json.dumps(error), started_at, status, job_id))
        return cur.rowcount > 0

    def prune(self, older_than_s: float, keep: int) -> int:
        """Delete finished jobs that finished more than ``older_than_s`` ago, and the oldest finished ones
        beyond ``keep`` jobs in all (their ids are kept as evicted, as long and as many); how many."""
        now = time.time()
        old = f"SELECT id FROM jobs WHERE status NOT IN {_UNFINISHED} AND finished_at < ?"
        over = (f"SELECT id FROM jobs WHERE status NOT IN {_UNFINISHED} ORDER BY finished_at "
                f"LIMIT MAX(0, (SELECT COUNT(*) FROM jobs) - ?)")
        deleted = 0
        for select, arg in ((old, now - older_than_s), (over, keep)):
            with self._lock:
                self._db.execute("BEGIN")
                try:
                    self._db.execute(f"INSERT OR REPLACE INTO evicted SELECT id, ? FROM ({select})", (now, arg))
                    deleted += self._db.execute(f"DELETE FROM jobs WHERE id IN ({select})", (arg,)).rowcount
                    self._db.execute("COMMIT")
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
        self._exec("DELETE FROM evicted WHERE evicted_at < ? OR id IN (SELECT id FROM evicted ORDER BY evicted_at "
                   "DESC LIMIT -1 OFFSET ?)", (now - older_than_s, max(keep, 1)))
        return deleted

    def evicted_at(self, job_id: str) -> float | None:
        """When :meth:`prune` deleted the job, if it did (and still remembers)."""
        row = self._exec("SELECT evicted_at FROM evicted WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else float(row[0])

    def count(self) -> int:
        return int(self._exec("SELECT COUNT(*) FROM jobs").fetchone()[0])

    def interrupt_unfinished(self, message: str) -> int:
        """Mark every queued or running job interrupted; how many there were."""
        cur = self._exec(f"UPDATE jobs SET status = 'interrupted', finished_at = ?, error = ? "
                         f"WHERE status IN {_UNFINISHED}",
                         (time.time(), json.dumps({"code": "interrupted", "message": message})))
        return cur.rowcount

    def get(self, job_id: str) -> dict[str, Any] | None:
        """The job as the API shows it, or None."""
        raw = self.render(job_id)
        return None if raw is None else json.loads(raw)

    def render(self, job_id: str) -> bytes | None:
        """The job as the API's JSON, its stored result spliced in undecoded; None if there is none."""
        row = self._exec("SELECT id, status, progress, method, kind, created_at, started_at, finished_at, result, "
                         "error FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            return None
        jid, status, progress, method, kind, created, started, finished, result, error = row
        head = json.dumps({"id": jid, "status": status, "progress": progress, "method": method, "kind": kind,
                           "created_at": iso(created), "started_at": iso(started),
                           "finished_at": iso(finished)}, separators=(",", ":")).encode()
        return b"".join((head[:-1], b',"result":', _json(result), b',"error":', _json(error), b"}"))

    def close(self) -> None:
        with self._lock:
            self._db.close()


class JobManager:
    """Submits jobs through :class:`~service.compute.Compute` and records their life in a :class:`JobStore`."""

    def __init__(self, store: JobStore, compute: Compute) -> None:
        self.store = store
        self.compute = compute
        self._tasks: dict[str, Task] = {}
        self._closing = False
        self._store_error: str | None = None
        self._outcomes: dict[str, dict[str, Any]] = {}   # failed outcomes the store could not take

    @property
    def store_degraded(self) -> bool:
        """Whether the last write to the store failed (``/readyz`` reports it)."""
        return self._store_error is not None

    def submit(self, payload: Query | Reach) -> str:
        """Store and queue a job; its id.  :class:`ApiError` 503 when the queue is full or the job cannot be
        stored (nothing stored)."""
        settings = self.compute.settings
        job_id = uuid.uuid4().hex
        retry = {"Retry-After": str(settings.retry_after_s)}
        try:
            self.store.prune(settings.job_retention_s, settings.max_jobs - 1)
            if self.store.count() - len(self._outcomes) >= settings.max_jobs:
                raise ApiError(503, "jobs_full", f"{settings.max_jobs} unfinished jobs are stored (max_jobs); "
                               "retry later", headers=retry)
            self._write(self.store.create, job_id, payload.method, request_id.get(),
                        "reach_set" if isinstance(payload, Reach) else "underapprox")
        except sqlite3.Error as exc:
            raise ApiError(503, "store_unavailable", f"the job store cannot take a new job ({exc}); retry later",
                           headers=retry) from None
        try:
            task, submitted = self.compute.submit(
                payload, task_id=job_id, on_start=lambda pid: self._write(self.store.start, job_id),
                on_progress=lambda f: self._write(self.store.progress, job_id, f))
        except ApiError:
            self._write(self.store.delete, job_id)
            raise
        self._tasks[job_id] = task
        task.future.add_done_callback(lambda f: self._finished(job_id, f, submitted))
        return job_id

    def _write(self, write: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """A store write, tried twice; on failure the store is degraded and the error raised."""
        try:
            out = write(*args, **kwargs)
        except sqlite3.Error:
            try:
                out = write(*args, **kwargs)
            except sqlite3.Error as exc:
                if self._store_error is None:
                    log.error("the job store is degraded: %s", exc)
                self._store_error = str(exc)
                raise
        self._store_error = None
        return out

    def _finished(self, job_id: str, future: Future[Any], submitted: float) -> None:
        self._tasks.pop(job_id, None)
        try:
            status, outcome = self._outcome(future, submitted)
            if self._record(job_id, status, outcome):
                self.compute.metrics.jobs.labels("failed" if job_id in self._outcomes else status).inc()
        except Exception:
            log.exception("could not record the outcome of job %s", job_id)

    def _outcome(self, future: Future[Any], submitted: float) -> tuple[str, dict[str, Any]]:
        """The job's status and the rest of :meth:`JobStore.finish`'s arguments."""
        if future.cancelled():
            if self._closing:
                return "interrupted", {"error": {"code": "interrupted",
                                                 "message": "the service stopped before the job finished"}}
            return "cancelled", {"error": {"code": "cancelled", "message": "cancelled by request"}}
        if (exc := future.exception()) is None:
            raw = future.result()   # its start event may still be on its way: take the worker's clock
            return "succeeded", {"result": self.compute.finish(raw, submitted),
                                 "started_at": raw.worker.started_at}
        err = self.compute.failure(exc)
        code = err.code if isinstance(err, ApiError) else "validation_error"
        return "failed", {"error": {"code": code, "message": str(err)}}

    def _record(self, job_id: str, status: str, outcome: dict[str, Any]) -> bool:
        """Write the outcome (twice at most); failing that, the job fails with a ``store_error``, written
        if it fits, else kept in memory.  False if the job had already finished."""
        try:
            return bool(self._write(self.store.finish, job_id, status, **outcome))
        except sqlite3.Error as exc:
            error = {"code": "store_error", "message": f"the job's outcome ({status}) could not be stored ({exc}); "
                     "the server log has details"}
        try:
            return bool(self.store.finish(job_id, "failed", error=error))
        except sqlite3.Error:
            self._outcomes[job_id] = {"status": "failed", "error": error, "finished_at": time.time()}
            return True

    def evicted_at(self, job_id: str) -> float | None:
        """When the job was deleted to keep ``max_jobs`` or ``job_retention_s``, if it was."""
        return self.store.evicted_at(job_id)

    def render(self, job_id: str) -> bytes | None:
        """The job as the API's JSON, or None (an outcome kept in memory overrides the stored row)."""
        body = self.store.render(job_id)
        kept = self._outcomes.get(job_id)
        if body is None or kept is None:
            return body
        job = json.loads(body)
        job.update(status=kept["status"], error=kept["error"], result=None, finished_at=iso(kept["finished_at"]))
        return json.dumps(job, separators=(",", ":")).encode()

    def cancel(self, job_id: str) -> None:
        """Cancel a queued or running job (a running one has its worker killed)."""
        task = self._tasks.get(job_id)
        if task is not None:
            task.cancel()

    def task_pid(self, job_id: str) -> int | None:
        """The worker pid running a job, once it started (for operators and tests)."""
        return self.compute.executor.task_pid(job_id)

    def begin_shutdown(self) -> None:
        """From now on a cancelled job is recorded as interrupted, not cancelled."""
        self._closing = True

    def finish_shutdown(self) -> None:
        n = self.store.interrupt_unfinished("the service stopped before the job finished")
        if n:
            log.warning("marked %d unfinished jobs interrupted", n)
