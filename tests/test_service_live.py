"""Against a real uvicorn server on a loopback port with a real process pool, through httpx and
:mod:`service.client`: every endpoint, the cache, jobs with progress, cancellation, a worker
killed mid-job, the time limit, a full queue, and auth."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from service.client import (
    AsyncClient,
    Client,
    InvalidRequestError,
    NotFoundError,
    OverloadedError,
    UnauthorizedError,
)
from service.testing.servers import N40, X40, LiveServer, di_request, timed_request

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("live"), workers=2, timeout_grace_s=5.0) as s:
        yield s


@pytest.fixture
def client(server: LiveServer) -> Iterator[Client]:
    with Client(server.url, timeout=60) as c:
        yield c


def _wait_running(client: Client, job_id: str, timeout: float = 30) -> None:
    end = time.monotonic() + timeout
    while client.get_job(job_id).status != "running":
        assert time.monotonic() < end, "the job never started"
        time.sleep(0.02)


def test_operations_endpoints(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        assert http.get("/healthz").json() == {"status": "ok"}
        ready = http.get("/readyz").json()
        assert ready == {"status": "ready", "workers": 2, "in_flight": 0, "capacity": 130, "store": "ok"}
        metrics = http.get("/metrics")
        assert metrics.headers["content-type"].startswith("text/plain")
        assert "reachavoid_queue_depth" in metrics.text
        docs = http.get("/docs")
        assert docs.status_code == 200 and "swagger" in docs.text.lower()
        assets = re.findall(r'(?:src|href)="([^"]+)"', docs.text)      # all served here: /docs works offline
        assert len(assets) >= 3 and not [a for a in assets if not a.startswith("/")], assets
        for asset in assets:
            got = http.get(asset)
            assert got.status_code == 200 and len(got.content) > 100, asset
        assert "/v1/underapprox" in http.get("/openapi.json").json()["paths"]


def test_ftbu_reproduces_the_reference_value(client: Client) -> None:
    answer = client.underapprox(di_request("ftbu", tolerance=5e-3) | {"x0": [[0.1, 0.9], [-0.1, -0.9]]})
    assert answer.method == "ftbu"
    for res in answer.results:
        # reference values (docs/method.md): W*(x1) = W*(x2) ~ 0.434; the bound is certified below the truth
        assert 0.40 < res.lower_bound <= res.estimate < 0.44
        assert res.status == "optimal" and res.bound_source == "sampled"
        assert len(res.input_sequence) == 10
    assert answer.timing.total_s >= answer.timing.solve_s > 0


def test_alias_and_raw_http(server: LiveServer) -> None:
    with httpx.Client(base_url=server.url) as http:
        response = http.post("/underapprox", json=di_request("chance"), headers={"X-Request-ID": "planner-7"})
    assert response.status_code == 200
    assert response.headers["x-request-id"] == "planner-7"
    assert response.json()["results"][0]["bound_source"] == "boole"


def test_dp(client: Client) -> None:
    answer = client.underapprox(di_request("dp", grid_spacing=0.05))
    (res,) = answer.results
    assert abs(res.value - 0.479) < 0.03          # reference values (docs/method.md): converged V*(x1) ~ 0.479
    assert len(res.first_input) == 1 and -1 <= res.first_input[0] <= 1
    assert answer.grid is not None and answer.grid.cells > 1000


def test_repeated_system_hits_the_cache(client: Client) -> None:
    body = timed_request(5.0, x0=[0.0] * N40) | {"method": "chance", "options": {"time_limit_s": 5.0}}
    body["system"]["disturbance"]["cov"] = (0.02 * np.eye(N40)).tolist()     # a system no other test uses
    answers = [client.underapprox(body) for _ in range(8)]
    assert len({a.cache.key for a in answers}) == 1
    hits = [a.timing.precompute_s + a.timing.solve_s for a in answers if a.cache.hit]
    misses = [a.timing.precompute_s + a.timing.solve_s for a in answers if not a.cache.hit]
    assert 1 <= len(misses) <= 2 and len(hits) >= 6      # one miss per worker process at most
    assert all(a.timing.precompute_s == 0.0 for a in answers if a.cache.hit)
    # how much faster a hit is: bench/time_limits.py (a timing figure, not a test)


def test_job_lifecycle_with_progress(server: LiveServer, client: Client) -> None:
    # the request certifies until its time limit (shared by the initial states), so the batch
    # outlasts many polls whatever the engine's speed
    x0s = [X40, X40[::-1], [2.5] * N40, [0.0] * N40] * 2
    with httpx.Client(base_url=server.url) as http:
        response = http.post("/v1/jobs", json=timed_request(4.0, x0=x0s))
    assert response.status_code == 202
    job_id = response.json()["id"]
    assert response.json()["status"] == "queued"
    assert response.headers["location"] == f"/v1/jobs/{job_id}"
    seen = set()
    while (job := client.get_job(job_id)).status in ("queued", "running"):
        seen.add(job.progress)
        time.sleep(0.01)
    assert job.status == "succeeded", job
    assert job.progress == 1.0 and job.error is None
    assert any(0 < p < 1 for p in seen), seen
    assert [r.x0 for r in job.result.results] == x0s
    assert all(0.9 < r.lower_bound <= 1.0 for r in job.result.results)   # W* ~ 0.999 and 0.984 (docs/method.md)
    assert job.started_at is not None and job.finished_at >= job.started_at


def test_cancel_a_running_job(server: LiveServer, client: Client) -> None:
    job_id = client.submit_job(timed_request(60.0)).id
    _wait_running(client, job_id)
    pid = server.jobs.task_pid(job_id)
    assert pid is not None
    t0 = time.monotonic()
    job = client.cancel_job(job_id)
    assert job.status == "cancelled" and job.error.code == "cancelled"
    time.sleep(1.0)
    assert _alive(pid)                       # told to stop through its cancel flag: the worker lives on
    assert time.monotonic() - t0 < 5
    assert client.get_job(job_id).status == "cancelled"
    assert client.underapprox(di_request("chance")).results[0].lower_bound > 0.1


def test_worker_killed_mid_job_fails_only_that_job(server: LiveServer, client: Client) -> None:
    victim = client.submit_job(timed_request(60.0)).id
    _wait_running(client, victim)
    os.kill(server.jobs.task_pid(victim), signal.SIGKILL)
    job = client.wait_job(victim, timeout=30)
    assert job.status == "failed"
    assert job.error.code == "worker_died" and "signal 9" in job.error.message
    for _ in range(4):                       # the pool replaced the worker by itself
        assert client.underapprox(di_request("chance")).results[0].status == "optimal"
    assert client.ready().status == "ready"


def test_time_limit_returns_the_best_bound_so_far(client: Client) -> None:
    answer = client.underapprox(timed_request(1.0))
    (res,) = answer.results
    assert res.status == "time_limit"
    assert 0.98 < res.lower_bound <= 0.9836 + 0.0003   # certified so far (reference: W* ~ 0.98359 +- 0.00013)


def test_client_errors_are_typed(client: Client) -> None:
    bad = di_request("chance")
    bad["x0"] = [0.1, 0.9, 0.3]
    with pytest.raises(InvalidRequestError) as info:
        client.underapprox(bad)
    assert info.value.status == 422 and info.value.detail[0]["field"] == "x0"
    with pytest.raises(NotFoundError):
        client.get_job("no-such-job")


def test_chunked_oversized_body_is_a_413(server: LiveServer) -> None:
    def chunks() -> Iterator[bytes]:
        yield b'{"x0": ['
        for _ in range(700):
            yield b"[0.1, 0.9]," * 1000
        yield b"[0.1, 0.9]]}"
    with httpx.Client(base_url=server.url) as http:
        response = http.post("/v1/underapprox", content=chunks(), headers={"content-type": "application/json"})
    assert response.status_code == 413
    assert response.json()["code"] == "payload_too_large"


def test_async_client_concurrent_requests(server: LiveServer) -> None:
    async def go() -> list:
        async with AsyncClient(server.url) as c:
            return await asyncio.gather(*(c.underapprox(di_request("chance") | {"x0": [0.1 * k, 0.5]})
                                          for k in range(8)))
    answers = asyncio.run(go())
    assert [a.results[0].x0 for a in answers] == [[0.1 * k, 0.5] for k in range(8)]
    assert all(a.results[0].lower_bound >= 0 for a in answers)


def test_candidates_and_beliefs_through_both_clients(server: LiveServer) -> None:
    """Candidate plans ranked by bound, each equal to its own single-plan answer at 1 - (1 - c)/K;
    a belief's answer carries its covariance, and a bad one is a 422 naming ``x0.cov``."""
    plans = [[[-1.0]] * 9 + [[0.77]], [[0.0]] * 10, [[-1.0]] * 5 + [[0.0]] * 5]
    request = di_request("ftbu", confidence=0.9, seed=3)
    with Client(server.url, timeout=60) as c:
        ranked = c.certify_candidates(request, plans)
        alone = [c.underapprox(di_request("ftbu", confidence=1 - 0.1 / 3, seed=3) | {"input_sequence": U})
                 .results[0].lower_bound for U in plans]
        belief = {"mean": [0.1, 0.9], "cov": [[0.01, 0.0], [0.0, 0.0025]]}
        answer = c.underapprox(di_request("chance") | {"x0": belief}).results[0]
        with pytest.raises(InvalidRequestError) as info:
            c.underapprox(di_request("chance") | {"x0": {"mean": [0.1, 0.9], "cov": [[1.0, 2.0], [2.0, 1.0]]}})
    assert [r.lower_bound for r in ranked] == sorted(alone, reverse=True)
    assert sorted(r.candidate for r in ranked) == [0, 1, 2]            # type: ignore[type-var]
    assert all(r.lower_bound == alone[r.candidate] for r in ranked)    # type: ignore[index]
    assert answer.x0 == belief["mean"] and answer.x0_cov == belief["cov"] and 0 < answer.lower_bound < 0.43
    assert [d["field"] for d in info.value.detail] == ["x0.cov"]

    async def go() -> list:
        async with AsyncClient(server.url) as ac:
            return await ac.certify_candidates(request, plans)
    assert [r.lower_bound for r in asyncio.run(go())] == [r.lower_bound for r in ranked]


def test_a_large_batch_of_beliefs_is_split_in_order(server: LiveServer) -> None:
    """64 beliefs go out in parts to the two workers like points do, and come back in request order."""
    from worker import solve
    from worker.engine.model.reference import double_integrator
    beliefs = [{"mean": [0.05 * (k % 8) - 0.2, 0.9 - 0.1 * (k // 8)], "cov": [[0.01, 0.0], [0.0, 0.001 * (1 + k % 3)]]}
               for k in range(64)]
    r = httpx.post(server.url + "/v1/underapprox", json=di_request("chance") | {"x0": beliefs}, timeout=120)
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    assert [(res["x0"], res["x0_cov"]) for res in results] == [(b["mean"], b["cov"]) for b in beliefs]
    alone = solve(double_integrator(), beliefs[::21], "chance").results     # Boole's bound is deterministic
    assert [res["lower_bound"] for res in results[::21]] == pytest.approx([a.lower_bound for a in alone], abs=1e-12)


def test_full_queue_and_auth(tmp_path_factory: pytest.TempPathFactory) -> None:
    with LiveServer(tmp_path_factory.mktemp("full"), workers=1, queue_size=0, token="tok", retry_after_s=1) as s:
        with Client(s.url) as anonymous, pytest.raises(UnauthorizedError):
            anonymous.underapprox(di_request("chance"))
        with Client(s.url, token="tok") as c:
            assert c.health().status == "ok"
            busy = c.submit_job(timed_request(60.0)).id
            with pytest.raises(OverloadedError) as info:
                c.underapprox(di_request("chance"))
            assert info.value.status == 503 and info.value.retry_after == 1.0
            with httpx.Client(base_url=s.url, headers={"Authorization": "Bearer tok"}) as http:
                response = http.post("/v1/jobs", json=di_request("chance"))
                assert response.status_code == 503 and response.headers["retry-after"] == "1"
                assert response.json()["code"] == "queue_full"
            assert c.cancel_job(busy).status == "cancelled"
            # the stop is cooperative: the worker is free again within 1.5 s, not killed
            end = time.monotonic() + 1.5
            while True:
                try:
                    assert c.underapprox(di_request("chance")).results[0].status == "optimal"
                    break
                except OverloadedError:
                    assert time.monotonic() < end, "the cancelled job still holds the worker"
                    time.sleep(0.05)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:   # a zombie (exited, not yet reaped) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except OSError:   # FileNotFoundError, or ProcessLookupError when it is reaped while we read
        return False


def test_client_registers_and_uses_a_system(client: Client) -> None:
    body = di_request("chance")
    registered = client.register_system(body["system"])
    assert client.get_system(registered.id).system == registered.system
    answer = client.underapprox(body | {"system": registered.id})
    assert answer.results[0].bound_source == "boole"
    with pytest.raises(NotFoundError):
        client.get_system("sys_" + "f" * 24)
