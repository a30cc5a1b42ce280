"""service.jobs: the SQLite job store's life cycle and its persistence across reopening (a real database file)."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.jobs import JobStore


def test_a_job_goes_through_its_states_and_keeps_its_result(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite3")
    store.create("a", "ftbu", "rid-1")
    job = store.get("a")
    assert job is not None and job["status"] == "queued" and job["progress"] == 0.0 and job["started_at"] is None
    store.progress("a", 0.5)                                  # ignored: not running yet
    assert store.get("a")["progress"] == 0.0
    store.start("a")
    store.progress("a", 0.25)
    running = store.get("a")
    assert running["status"] == "running" and running["progress"] == 0.25 and running["started_at"] is not None
    assert store.finish("a", "succeeded", result={"results": [{"lower_bound": 0.43}]})
    done = store.get("a")
    assert done["status"] == "succeeded" and done["progress"] == 1.0
    assert done["result"] == {"results": [{"lower_bound": 0.43}]} and done["error"] is None
    assert done["finished_at"] >= done["started_at"] >= done["created_at"]
    assert not store.finish("a", "failed", error={"code": "x", "message": "y"})   # finished once only
    assert store.get("a")["status"] == "succeeded"
    assert store.get("missing") is None
    store.close()


@pytest.mark.slow
def test_reopening_keeps_finished_jobs_and_interrupts_the_rest(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite3"
    store = JobStore(path)
    for job_id in ("queued", "running", "failed"):
        store.create(job_id, "dp", None)
    store.start("running")
    store.finish("failed", "failed", error={"code": "worker_died", "message": "killed by signal 9"})
    store.close()
    again = JobStore(path)
    assert again.interrupt_unfinished("the service stopped") == 2
    assert again.get("queued")["status"] == again.get("running")["status"] == "interrupted"
    assert again.get("running")["error"] == {"code": "interrupted", "message": "the service stopped"}
    assert again.get("failed")["error"]["code"] == "worker_died"
    assert again.interrupt_unfinished("again") == 0
    again.delete("failed")
    assert again.get("failed") is None
    again.close()
