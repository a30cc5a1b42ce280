"""What only the process-pool executor does: hard timeouts that stop the worker, dying workers, a broken
pool healing itself, shutdown.  The contract every backend keeps (results, timeouts, the bounded queue,
cancellation, progress) is written once in ``test_dask.py``, parametrized over the pool and Dask.
Stdlib functions stand in for real work."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections.abc import Iterator

import pytest

from worker.execution import PoolExecutor, Task, TaskTimeout, WorkerDied, ping

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


@pytest.fixture(scope="module")
def executor() -> Iterator[PoolExecutor]:
    ex = PoolExecutor(workers=2, queue_size=2)
    ex.start()
    yield ex
    ex.shutdown()


def _wait_running(task: Task, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not (task.inner is not None and task.inner.running()):
        assert time.monotonic() < end, "the task never started"
        time.sleep(0.01)


def test_hard_timeout_stops_the_worker(executor: PoolExecutor) -> None:
    t0 = time.monotonic()
    task = executor.submit(time.sleep, 30, timeout=0.5)
    with pytest.raises(TaskTimeout, match="longer than 0.5 s"):
        task.future.result(timeout=10)
    assert time.monotonic() - t0 < 5
    assert executor.submit(abs, -1).future.result(timeout=30) == 1


def test_a_payload_that_cannot_be_pickled_fails_its_task_only(executor: PoolExecutor) -> None:
    """Pickling happens in the pool's monitor thread (never the submitter's): the error comes on the future."""
    task = executor.submit(abs, lambda: 1)
    with pytest.raises(Exception, match="pickle"):
        task.future.result(timeout=10)
    assert task.freed.result(timeout=10) is None
    assert executor.submit(abs, -3).future.result(timeout=30) == 3


def test_a_dying_worker_fails_only_its_task(executor: PoolExecutor) -> None:
    slow = executor.submit(time.sleep, 1.0)
    with pytest.raises(WorkerDied, match="exited with code 3") as info:
        executor.submit(os._exit, 3).future.result(timeout=10)
    assert info.value.exitcode == 3
    assert slow.future.result(timeout=10) is None            # the other worker's task is unaffected
    assert executor.submit(abs, -2).future.result(timeout=30) == 2


def test_a_worker_killed_while_idle_does_not_break_the_pool(executor: PoolExecutor) -> None:
    pid = executor.submit(ping, None).future.result(timeout=10)
    os.kill(pid, signal.SIGKILL)
    time.sleep(0.5)   # the monitor notices and starts a replacement
    assert executor.ready()
    results = [executor.submit(abs, -k).future.result(timeout=60) for k in range(1, 4)]
    assert results == [1, 2, 3]
    assert pid not in {executor.submit(ping, None).future.result(timeout=10) for _ in range(4)}


def test_shutdown_cancels_what_is_left() -> None:
    ex = PoolExecutor(workers=1, queue_size=1, context="spawn")
    ex.start()
    running = ex.submit(time.sleep, 30)
    queued = ex.submit(time.sleep, 30)
    t0 = time.monotonic()
    ex.shutdown(grace_s=0.2)
    assert time.monotonic() - t0 < 15
    assert running.future.cancelled() and queued.future.cancelled()
    assert not ex.ready()
    with pytest.raises(RuntimeError):
        ex.submit(abs, -1)


def quiet_cores(_payload: object = None) -> int:
    """What a task sees of the other workers (run in a worker)."""
    from worker.engine.support import cores
    return cores.idle()


def nap(seconds: float, progress: object = None) -> None:
    time.sleep(seconds)


def test_a_task_borrows_the_cores_of_quiet_workers_only(executor: PoolExecutor) -> None:
    """Another worker without a task for a while lends its core (worker.engine.support.cores); one running a
    task does not."""
    time.sleep(0.05)
    assert executor.submit(quiet_cores, None).future.result(10) == 1
    started = threading.Event()
    slow = executor.submit(nap, 1.0, on_start=lambda _pid: started.set())
    assert started.wait(10)
    assert executor.submit(quiet_cores, None).future.result(10) == 0
    assert slow.future.result(10) is None
    time.sleep(0.05)
    assert executor.submit(quiet_cores, None).future.result(10) == 1
