"""The Dask backend against a real ``LocalCluster`` (2 worker processes, 1 thread each): the executor
contract shared with the local pool (parametrized over both), a Dask worker killed mid-task, and the
service end to end over HTTP on the cluster."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterator
from concurrent.futures import CancelledError
from pathlib import Path

import dask
import httpx
import pytest
from distributed import LocalCluster

from service.client import Client
from service.models import UnderapproxRequest
from service.testing.servers import X40, LiveServer, di_request, timed_request
from worker.engine.support import stop
from worker.execution import Executor, PoolExecutor, QueueFull, TaskTimeout, WorkerDied, ping
from worker.execution.dask_cluster import DaskExecutor
from worker.tasks import query
from worker.tasks.payloads import Query

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


def nap(seconds: float, progress: Callable[[float], None] | None = None) -> int:
    """Sleep in two halves (reporting 0.5 and 1.0 when asked); the worker's pid."""
    for step in (0.5, 1.0):
        time.sleep(seconds / 2)
        if progress is not None:
            progress(step)
    return os.getpid()


def stoppable_nap(seconds: float, progress: Callable[[float], None] | None = None) -> float:
    """Sleep in 10 ms steps until ``seconds`` passed or the task is told to stop; the seconds slept."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds and not stop.past():
        time.sleep(0.01)
    return time.monotonic() - t0


def slow_to_stop(linger: float, progress: Callable[[float], None] | None = None) -> int:
    """Sleep until told to stop, then ``linger`` seconds more (a native call that takes its time to return)."""
    while not stop.past():
        time.sleep(0.01)
    time.sleep(linger)
    return os.getpid()


def die(code: int) -> None:
    os._exit(code)


@pytest.fixture(scope="module")
def cluster() -> Iterator[LocalCluster]:
    # one retry after a lost worker, then KilledWorker (the default allows 3)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def dask_executor(cluster: LocalCluster) -> Iterator[DaskExecutor]:
    ex = DaskExecutor(cluster.scheduler_address, queue_size=2)
    ex.start()
    yield ex
    ex.shutdown()


@pytest.fixture(scope="module")
def pool_executor() -> Iterator[PoolExecutor]:
    ex = PoolExecutor(workers=2, queue_size=2)
    ex.start()
    yield ex
    ex.shutdown()


@pytest.fixture(params=["pool", "dask"])
def executor(request: pytest.FixtureRequest) -> Executor:
    return request.getfixturevalue(f"{request.param}_executor")


def _wait(pids: list, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while not pids:
        assert time.monotonic() < end, "the task never started"
        time.sleep(0.01)


# --- the contract, on both backends ----------------------------------------------------------


def test_runs_functions_in_other_processes(executor: Executor) -> None:
    assert executor.submit(abs, -3).future.result(timeout=30) == 3
    pids = {executor.submit(ping, None).future.result(timeout=30) for _ in range(4)}
    assert os.getpid() not in pids
    assert executor.ready() and executor.workers == 2 and executor.capacity == 4


def test_timeout_fails_the_task_promptly(executor: Executor) -> None:
    task = executor.submit(nap, 8.0, timeout=0.5)
    with pytest.raises(TaskTimeout, match="longer than 0.5 s"):    # before the nap could end (no wall-clock bound:
        task.future.result(timeout=6)                               # a loaded machine only makes it later)
    assert executor.in_flight() == 0
    assert executor.submit(abs, -1).future.result(timeout=30) == 1


def test_bounded_queue_and_cancellation(executor: Executor) -> None:
    pids: list[int] = []
    tasks = [executor.submit(nap, 2.0, on_start=pids.append) for _ in range(executor.capacity)]
    assert executor.in_flight() == executor.capacity
    with pytest.raises(QueueFull):
        executor.submit(abs, -1)
    _wait(pids)
    for task in tasks:
        assert task.cancel()
        with pytest.raises(CancelledError):
            task.future.result(timeout=1)
    for task in tasks:                      # a nap does not check its stop: the running ones end on their own
        task.freed.result(timeout=10)
    assert executor.in_flight() == 0
    assert executor.submit(abs, -5).future.result(timeout=30) == 5


def test_a_cancelled_task_stops_through_its_flag_and_its_worker_lives_on(executor: Executor) -> None:
    pids: list[int] = []
    tasks = [executor.submit(stoppable_nap, 60.0, on_start=pids.append) for _ in range(executor.workers)]
    end = time.monotonic() + 20
    while len(pids) < executor.workers:
        assert time.monotonic() < end, "the naps never started"
        time.sleep(0.01)
    t0 = time.monotonic()
    for task in tasks:
        assert task.cancel()
    # every worker is free again at once: quick tasks run (a nap left running would hold one for a minute)
    assert [executor.submit(abs, -k).future.result(timeout=15) for k in range(2 * executor.workers)] == \
        list(range(2 * executor.workers))
    assert time.monotonic() - t0 < 15
    assert all(_alive(pid) for pid in pids)


def test_a_task_stops_at_its_deadline(executor: Executor) -> None:
    slept = executor.submit(stoppable_nap, 60.0, deadline_s=0.3).future.result(timeout=30)
    assert 0.3 <= slept < 5.0


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_progress_and_start_are_relayed(executor: Executor) -> None:
    payload = Query.from_body(UnderapproxRequest.model_validate(timed_request(1.0, x0=[X40, X40[::-1]])).model_dump())
    seen: list[tuple[str, float]] = []
    task = executor.submit(query.solve_query, payload, on_start=lambda pid: seen.append(("start", pid)),
                           on_progress=lambda f: seen.append(("progress", f)))
    out = task.future.result(timeout=60)
    assert len(out.body["results"]) == 2
    assert seen[0] == ("start", out.worker.pid)
    time.sleep(0.2)
    assert ("progress", 0.5) in seen
    assert all(kind == "progress" and f in (0.5, 1.0) for kind, f in seen[1:])


def test_exceptions_from_fn_come_back(executor: Executor) -> None:
    with pytest.raises(ValueError, match="invalid literal"):
        executor.submit(int, "x").future.result(timeout=30)


# --- Dask only -------------------------------------------------------------------------------


def test_a_cancelled_task_holds_its_worker_until_it_stopped_and_new_work_goes_to_a_free_one(
        dask_executor: DaskExecutor) -> None:
    """Told to stop, a task that takes 3 s to return keeps its worker (its slot is not freed, the scheduler
    still counts the worker busy): a task submitted right after the cancel runs on the other worker at once.
    (It runs before the tests that kill workers: after losing a worker mid-task, the scheduler may count the
    reruns as still processing on the new worker, which skews where it places work.)"""
    _until_workers(dask_executor, 2)
    pids: list[int] = []
    lingering = dask_executor.submit(slow_to_stop, 3.0, on_start=pids.append)
    _wait(pids)                               # its start event also told where it runs
    t0 = time.monotonic()
    assert lingering.cancel()
    quick = dask_executor.submit(ping, None)
    assert quick.future.result(timeout=30) != pids[0] and time.monotonic() - t0 < 2.0
    assert not lingering.freed.done() and dask_executor.in_flight() == 1
    lingering.freed.result(timeout=20)
    assert time.monotonic() - t0 >= 2.0 and dask_executor.in_flight() == 0


def test_a_worker_killed_mid_task_is_retried_and_others_complete(dask_executor: DaskExecutor) -> None:
    pids: list[int] = []
    victim = dask_executor.submit(nap, 4.0, timeout=30, on_start=pids.append)
    _wait(pids)
    first = pids[0]
    other = dask_executor.submit(nap, 0.5)
    os.kill(first, signal.SIGKILL)
    assert victim.future.result(timeout=60) != first          # the scheduler ran it again elsewhere
    assert len(pids) == 2 and pids[1] != first
    assert other.future.result(timeout=60) != first
    assert dask_executor.in_flight() == 0
    _until_workers(dask_executor, 2)


def test_a_task_that_keeps_killing_workers_fails_with_worker_died(dask_executor: DaskExecutor) -> None:
    fine = dask_executor.submit(nap, 0.2)
    with pytest.raises(WorkerDied, match="died"):
        dask_executor.submit(die, 3).future.result(timeout=60)
    assert isinstance(fine.future.result(timeout=60), int)
    _until_workers(dask_executor, 2)
    assert dask_executor.submit(abs, -2).future.result(timeout=30) == 2


def _until_workers(ex: DaskExecutor, n: int, timeout: float = 30.0) -> None:
    """Wait for the nannies to bring the cluster back to ``n`` workers."""
    assert ex._client is not None
    ex._client.wait_for_workers(n, timeout=timeout)


def test_service_end_to_end_on_dask(cluster: LocalCluster, tmp_path: Path) -> None:
    cluster.wait_for_workers(2, timeout=60)     # earlier tests kill workers; their nannies restart them
    with LiveServer(tmp_path, scheduler=cluster.scheduler_address, queue_size=4) as server, \
            Client(server.url, timeout=60) as client:
        with httpx.Client(base_url=server.url) as http:
            assert http.get("/readyz").json() == {"status": "ready", "workers": 2, "in_flight": 0,
                                                  "capacity": 6, "store": "ok"}
            answer = http.post("/v1/underapprox", json=di_request("ftbu", tolerance=5e-3))
        assert answer.status_code == 200, answer.text
        res = answer.json()["results"][0]
        assert 0.40 < res["lower_bound"] <= res["estimate"] < 0.44       # reference values (docs/method.md): W* ~ 0.434
        job_id = client.submit_job(timed_request(1.0, x0=[X40, X40[::-1]])).id
        seen = set()
        while (job := client.get_job(job_id)).status in ("queued", "running"):
            seen.add(job.progress)
            time.sleep(0.05)
        assert job.status == "succeeded" and job.progress == 1.0
        for r in job.result.results:     # what a 1 s limit reaches under load is a figure: bench/time_limits.py
            assert r.status in ("optimal", "time_limit") and 0.0 <= r.lower_bound and r.estimate <= 1.0
            # a sampled bound lies below its estimate; Boole's exact bound (near-certain events: W* ~ 0.999)
            # may lie above the sampled estimate by that estimate's noise and rounding (400 factors of 4 eps)
            slack = 0.0 if r.bound_source == "sampled" else 4 * (r.std_error or 0.0) + 400 * 4 * 2.0 ** -52
            assert r.lower_bound <= r.estimate + slack, (r.bound_source, r.lower_bound, r.estimate, r.std_error)
        assert server.jobs.task_pid(job_id) is None
