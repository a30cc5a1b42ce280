"""``python -m service`` as a real process: jobs survive a crash and a graceful stop on the same
SQLite file (finished ones readable, unfinished ones ``interrupted``, never a 404)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest

from service.client import Client
from service.testing.servers import ServerProcess, di_request, timed_request

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


def _wait_running(client: Client, job_id: str) -> None:
    end = time.monotonic() + 30
    while client.get_job(job_id).status != "running":
        assert time.monotonic() < end, "the job never started"
        time.sleep(0.02)


def test_jobs_survive_a_crash_and_a_graceful_stop(tmp_path: Path) -> None:
    with ServerProcess(tmp_path, "--workers", "1") as first, Client(first.url) as c:
        done = c.submit_job(di_request("chance")).id
        assert c.wait_job(done, timeout=30).status == "succeeded"
        crashed = c.submit_job(timed_request(60.0)).id
        _wait_running(c, crashed)
        first.crash()                                  # SIGKILL: no shutdown code runs

    quick_stop = {"REACHAVOID_SHUTDOWN_GRACE_S": "0.5"}
    with ServerProcess(tmp_path, "--workers", "1", env=quick_stop) as second, Client(second.url) as c:
        job = c.get_job(done)
        assert job.status == "succeeded" and job.result.results[0].lower_bound > 0.1
        job = c.get_job(crashed)
        assert job.status == "interrupted" and job.error.code == "interrupted"
        assert "restarted" in job.error.message
        stopped = c.submit_job(timed_request(60.0)).id
        _wait_running(c, stopped)
        t0 = time.monotonic()
        assert second.terminate() in (0, -signal.SIGTERM)   # SIGTERM: a graceful shutdown
        assert time.monotonic() - t0 < 20
    assert "Application shutdown complete" in second.log.read_text()

    with ServerProcess(tmp_path, "--workers", "1") as third, Client(third.url) as c:
        job = c.get_job(stopped)
        assert job.status == "interrupted" and "stopped before" in job.error.message
        assert c.get_job(crashed).status == "interrupted"
        assert c.underapprox(di_request("chance")).results[0].status == "optimal"
    assert "Traceback" not in (tmp_path / f"server-{third.port}.log").read_text()
