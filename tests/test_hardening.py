"""Hardening (issue 10): each test reproduces one way a request could hurt the service, against a live
server (uvicorn on loopback, the real process pool), and checks it is now refused or bounded."""

from __future__ import annotations

import copy
import gc
import json
import os
import signal
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import pytest

from service import offload
from service.testing.servers import (
    DI,
    X40_SLOW,
    LimitedServer,
    LiveServer,
    ServerProcess,
    big_system,
    di_request,
    healthz_worst,
    timed_request,
    wait_for,
)
from worker.engine.model.reference import as_request, chain_problem
from worker.engine.support.cache import ByteCache

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

MEMORY_MB = 512


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("hardening"), workers=2, worker_memory_mb=MEMORY_MB,
                    max_result_mb=4.0, queue_size=1, max_queue_wait_s=1.5, max_jobs=4, max_systems=2) as s:
        yield s


@pytest.fixture(scope="module")
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def _fields(response: httpx.Response) -> list[str]:
    assert response.status_code == 422, (response.status_code, response.text[:500])
    return [d["field"] for d in response.json()["detail"]]


# --- 1-3: memory -----------------------------------------------------------------------------

def test_1_point_sets_beyond_the_memory_budget_are_refused(http: httpx.Client) -> None:
    """min_points = 2^24 on the double integrator asked for ~21 GB of points (a 500 or host OOM)."""
    t0 = time.monotonic()
    r = http.post("/v1/underapprox", json=di_request("ftbu", min_points=1 << 24, max_points=1 << 24))
    assert "options.min_points" in _fields(r) and "worker memory" in r.json()["message"]
    assert time.monotonic() - t0 < 5.0
    r = http.post("/v1/underapprox", json=di_request("ftbu", randomizations=1024, optimizer_points=1 << 20))
    assert "options.optimizer_points" in _fields(r)
    ok = http.post("/v1/underapprox", json=di_request("ftbu", tolerance=1e-2))    # the defaults still run
    assert ok.status_code == 200 and ok.json()["results"][0]["lower_bound"] > 0


def test_2_a_precomputation_that_can_never_fit_is_refused(http: httpx.Client) -> None:
    """n = m = 100, N = 100: ~2.4 GB of per-problem matrices from a 150 KB body, cached per system."""
    body = big_system(100, 100, 100)
    r = http.post("/v1/underapprox", json=body | {"method": "chance"})
    assert _fields(r)[0] == "system" and "precomputation" in r.json()["message"]


def test_2_the_cache_is_bounded_in_bytes_and_never_keeps_an_oversized_entry() -> None:
    cache = ByteCache(max_bytes=1000)
    assert not cache.put("big", np.zeros(200))          # 1600 bytes: not kept
    assert cache.get("big") is None and cache.bytes == 0
    for k in range(5):
        cache.put(k, np.zeros(50))                       # 400 bytes each
    assert cache.bytes <= 1000 and len(cache) == 2 and cache.get(4) is not None and cache.get(0) is None
    cache.make_room(900)
    assert cache.bytes <= 100


def test_3_a_dp_value_function_beyond_the_result_limit_is_refused(http: httpx.Client) -> None:
    """A ~600-byte DP request with return_value_function on a fine grid stored a 92 MB result."""
    body = di_request("dp", grid_spacing=0.002, input_spacing=0.5, return_value_function=True)
    r = http.post("/v1/jobs", json=body)
    assert "options.return_value_function" in _fields(r) and "max_result_mb" in r.json()["message"]
    small = copy.deepcopy(body)
    small["options"]["grid_spacing"] = 0.05
    assert http.post("/v1/underapprox", json=small).status_code == 200


def test_3_a_large_job_result_is_stored_compactly_and_served_whole(server: LiveServer, http: httpx.Client) -> None:
    """The 92 MB result row was stored as JSON text and decoded and re-encoded on every GET."""
    body = di_request("dp", grid_spacing=0.01, input_spacing=0.5, return_value_function=True)
    job = http.post("/v1/jobs", json=body).json()["id"]
    wait_for(lambda: http.get(f"/v1/jobs/{job}").json()["status"] != "queued", 30.0)
    wait_for(lambda: http.get(f"/v1/jobs/{job}").json()["status"] != "running", 60.0)
    got = http.get(f"/v1/jobs/{job}")
    assert got.json()["status"] == "succeeded", got.text[:300]
    now = http.post("/v1/underapprox", json=body).json()          # the same grid DP, answered directly
    value, direct = got.json()["result"]["grid"]["value_function"], now["grid"]["value_function"]
    assert np.size(value["values"]) > 10_000 and value == direct
    with sqlite3.connect(server.settings.jobs_path) as db:
        stored = db.execute("SELECT length(result) FROM jobs WHERE id = ?", (job,)).fetchone()[0]
    assert stored < len(got.content) / 2, (stored, len(got.content))


def test_3_a_reach_set_whose_hull_cannot_be_answered_is_refused_at_once(http: httpx.Client) -> None:
    """1024 directions in an 8-D slice: qhull alone took 94 s for the 3.5 million facets (241 MB of rows, a
    ~700 MB answer).  Refused in validation; a 4-D slice with 64 directions still runs."""
    def body(n: int, directions: int) -> dict[str, Any]:
        b = as_request(chain_problem(n, 1.5, 1.0), [0.0] * n, method="chance")
        del b["x0"]
        return b | {"threshold": 0.3, "directions": directions}
    t0 = time.monotonic()
    r = http.post("/v1/reach_sets", json=body(8, 1024))
    assert _fields(r) == ["directions"] and "facets" in r.json()["message"] and time.monotonic() - t0 < 5.0
    ok = http.post("/v1/reach_sets", json=body(4, 64))
    assert ok.status_code == 200 and len(ok.json()["vertices"]) == 64


# --- 4-5: the event loop and connections -----------------------------------------------------

def test_4_huge_malformed_bodies_neither_block_the_loop_nor_answer_megabytes(tmp_path: Path) -> None:
    """x0 = [["a","b"]] * 200000 (2.4 MB) took 11.6 s and returned 51 MB; three at once stalled /healthz
    19.8 s.  Three x0 = [[0]] * 750000 (3 MB) still stalled it 2.1-2.6 s (garbage collection in the decoder)."""
    bodies = [json.dumps(di_request("chance") | {"x0": [["a", "b"]] * 200_000}),
              json.dumps(di_request("chance") | {"x0": [[0]] * 750_000}, separators=(",", ":"))]
    with ServerProcess(tmp_path, "--workers", "1") as s:      # the clients in another process than the server
        for body in bodies:
            def post(body: str = body) -> httpx.Response:
                return httpx.post(s.url + "/v1/underapprox", content=body,
                                  headers={"content-type": "application/json"}, timeout=60)
            worst, answers = healthz_worst(s.url, post)
            assert worst < 1.0, worst          # 0.05-0.55 s on an idle machine (bench/hardening.py)
            for r in answers:
                assert r.status_code == 422 and len(r.content) < 20_000 and len(r.json()["detail"]) <= 50


def test_4_the_collector_pauses_while_any_body_is_parsed_and_then_resumes() -> None:
    pause = offload._GCPause()
    assert gc.isenabled()
    with pause:
        with pause:
            assert not gc.isenabled()
        assert not gc.isenabled()                 # another parser still runs
    assert gc.isenabled()
    gc.disable()
    try:
        with pause:
            pass
        assert not gc.isenabled()                 # it was off before: left off
    finally:
        gc.enable()


def test_4_validation_linear_programs_are_bounded(http: httpx.Client) -> None:
    """An n = 4 DP tube of 1000 distinct polytopes blocked /healthz 13.4 s with its LPs."""
    H = np.vstack([np.eye(4), -np.eye(4)])
    tube = [{"H": H.tolist(), "g": [1.0 + 1e-3 * k] * 8} for k in range(1000)]
    body = {"system": {"A": np.eye(4).tolist(), "B": [[0.1]] * 4,
                       "disturbance": {"type": "gaussian", "mean": [0.0] * 4, "cov": (0.01 * np.eye(4)).tolist()}},
            "horizon": 1000, "input_set": {"lower": [-1.0], "upper": [1.0]}, "tube": tube, "x0": [0.0] * 4,
            "method": "dp", "options": {"grid_spacing": 0.5}}
    t0 = time.monotonic()
    r = http.post("/v1/underapprox", json=body)
    assert "tube" in _fields(r) and "max_validation_lps" in r.json()["message"]
    assert time.monotonic() - t0 < 3.0


def test_5_idle_partial_connections_do_not_take_the_service_down(tmp_path: Path) -> None:
    """20,400 sockets that sent part of a request head and went silent took the service down."""
    with LimitedServer(tmp_path, 700, "--workers", "1", env={"REACHAVOID_HEADER_TIMEOUT_S": "2"}) as s:
        socks = []
        for _ in range(1000):                        # more than the server has file descriptors
            c = socket.create_connection(("127.0.0.1", s.port), timeout=5)
            c.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            socks.append(c)
        try:
            worst = 0.0
            for _ in range(5):
                t0 = time.monotonic()
                assert httpx.get(s.url + "/healthz", timeout=5).status_code == 200
                worst = max(worst, time.monotonic() - t0)
            assert worst < 1.0
            try:    # refused: a 400, or the connection closed while the client still sends
                big = httpx.get(s.url + "/healthz", headers={"X-Big": "a" * (1 << 20)}, timeout=10).status_code
            except httpx.TransportError:
                big = 400
            assert big == 400
            many = [(f"X-H{i}", "1") for i in range(200)]
            assert httpx.get(s.url + "/healthz", headers=many, timeout=10).status_code == 431
            last = socks[-1]                         # not evicted: closed by the head deadline
            last.settimeout(10)
            t0 = time.monotonic()
            assert last.recv(1) == b"" and 1.0 < time.monotonic() - t0 < 6.0
        finally:
            for c in socks:
                c.close()


# --- 6-7: deadlines and abandoned work -------------------------------------------------------

def test_6_a_batch_past_its_time_limit_answers_what_is_done(http: httpx.Client) -> None:
    """32 x0 with time_limit_s = 2 answered 504 at 12 s and lost every finished result; mc_samples = 1e7
    ignored the limit."""
    body = timed_request(2.0, x0=[[v + 0.01 * i for v in X40_SLOW] for i in range(32)])
    body["options"] |= {"mc_samples": 10_000_000}
    t0 = time.monotonic()
    r = http.post("/v1/underapprox", json=body)
    elapsed = time.monotonic() - t0
    assert r.status_code == 200, r.text[:300]
    results = r.json()["results"]
    assert len(results) == 32 and elapsed < 2.0 + 4.0
    # every x0 has a bound: the ones not refined in time keep their quick first-pass answer (Boole's
    # bound at least, which may be 0); finished answers keep their Monte Carlo check (cut at the deadline)
    assert all(q["lower_bound"] is not None and 0.0 <= q["lower_bound"] <= 1.0 for q in results)
    checked = [q for q in results if q["mc_estimate"] is not None]
    quick = [q for q in results if q["mc_estimate"] is None]
    assert checked
    assert all(q["status"] == "time_limit" and "quick answer" in q["message"] for q in quick)


def _in_flight(http: httpx.Client) -> int:
    return http.get("/readyz").json()["in_flight"]


def test_7_a_disconnected_client_frees_its_worker(server: LiveServer, http: httpx.Client) -> None:
    """Two abandoned time_limit_s = 600 requests held both workers for 10 minutes."""
    with pytest.raises(httpx.ReadTimeout):
        httpx.post(server.url + "/v1/underapprox", json=timed_request(60.0), timeout=1.5)
    assert wait_for(lambda: _in_flight(http) == 0, 10.0) < 10.0


def test_7_queue_wait_is_bounded_and_readyz_says_full(http: httpx.Client) -> None:
    """130 abandoned requests made every new request a 503 while /readyz said ready.  (Both jobs must be
    running first: a worker stopped by an earlier test is replaced meanwhile, so no fixed wait is needed.)"""
    jobs = [http.post("/v1/jobs", json=timed_request(20.0)).json()["id"] for _ in range(2)]
    try:
        wait_for(lambda: all(http.get(f"/v1/jobs/{j}").json()["status"] == "running" for j in jobs), 20.0)
        t0 = time.monotonic()
        r = http.post("/v1/underapprox", json=di_request("chance"))
        assert r.status_code == 503 and r.json()["code"] == "queue_wait" and "Retry-After" in r.headers
        assert time.monotonic() - t0 < 1.5 + 2.0
        third = http.post("/v1/jobs", json=timed_request(20.0)).json()["id"]
        jobs.append(third)
        ready = http.get("/readyz")
        assert ready.status_code == 503 and ready.json()["status"] == "not_ready"
    finally:
        for j in jobs:
            http.delete(f"/v1/jobs/{j}")
    wait_for(lambda: http.get("/readyz").status_code == 200, 10.0)


# --- 8: shutdown and crashes -----------------------------------------------------------------

def test_8_sigterm_with_requests_in_flight_exits_within_the_grace(tmp_path: Path) -> None:
    """SIGTERM with synchronous requests in flight: the process was still up 70 s later (then 6-8 s with a
    5 s grace: pebble waited 3 s for a busy worker to honour SIGTERM).  Now the request answers 503."""
    answers: list[httpx.Response] = []
    with ServerProcess(tmp_path, "--workers", "1", env={"REACHAVOID_SHUTDOWN_GRACE_S": "2"}) as s:
        client = threading.Thread(target=lambda: answers.append(
            httpx.post(s.url + "/v1/underapprox", json=timed_request(60.0), timeout=90)), daemon=True)
        client.start()
        wait_for(lambda: httpx.get(s.url + "/readyz").json()["in_flight"] == 1, 10.0)
        time.sleep(0.5)
        t0 = time.monotonic()
        s.terminate()
        assert time.monotonic() - t0 < 2.0
        client.join(10)
    assert [r.status_code for r in answers] == [503] and answers[0].json()["code"] == "cancelled"


def test_8_workers_exit_when_the_service_is_killed(tmp_path: Path) -> None:
    """SIGKILL of the main process left the fork server, manager and busy workers running for 610 s."""
    with ServerProcess(tmp_path, "--workers", "2") as s:
        assert s.proc is not None
        job = httpx.post(s.url + "/v1/jobs", json=timed_request(60.0)).json()["id"]
        wait_for(lambda: httpx.get(f"{s.url}/v1/jobs/{job}").json()["status"] == "running", 20.0)
        children = psutil.Process(s.proc.pid).children(recursive=True)
        assert len(children) >= 3
        os.kill(s.proc.pid, signal.SIGKILL)          # the main process only, not its group
        s.proc.wait(10)
        gone, alive = psutil.wait_procs(children, timeout=10)
        assert not alive, [p.cmdline()[:3] for p in alive]


# --- 9-10: valid input, 500 answer; one DP grid count ---------------------------------------

def test_9_valid_inputs_that_answered_500(http: httpx.Client) -> None:
    fixed = {"input_set": {"lower": [0.0], "upper": [0.0]}}
    for method in ("ftbu", "chance"):
        r = http.post("/v1/underapprox", json=di_request(method) | fixed)
        assert r.status_code == 200 and r.json()["results"][0]["input_sequence"] == [[0.0]] * 10
    r = http.post("/v1/underapprox", json=di_request("ftbu", tolerance=1e-160, time_limit_s=3.0))
    # the schema now bounds the tolerance (422); the engine's sizing no longer overflows either way
    assert (r.status_code == 200 and 0.0 < r.json()["results"][0]["lower_bound"] < 1.0) or \
        _fields(r) == ["options.tolerance"]
    huge = {"lower": [-1.7e308, -1.7e308], "upper": [1.7e308, 1.7e308]}
    for body, field in [(di_request("dp", grid_spacing=1e-320), "options.grid_spacing"),
                        (di_request("dp", input_spacing=1e-320), "options.input_spacing"),
                        (di_request("dp") | {"safe_set": huge}, "options.grid_spacing"),
                        (di_request("dp") | {"input_set": {"lower": [-1.7e308], "upper": [1.7e308]}},
                         "options.input_spacing")]:
        assert field in _fields(http.post("/v1/underapprox", json=body))


def test_10_validation_counts_the_dp_grid_as_the_engine_builds_it(http: httpx.Client) -> None:
    """m = 13, input box [-1, 1]^13, input_spacing 1.999 passed as 8,192 inputs and ran 1,594,323."""
    body = di_request("dp", input_spacing=1.999)
    body["system"]["B"] = [[0.005] * 13, [0.1] * 13]
    body["input_set"] = {"lower": [-1.0] * 13, "upper": [1.0] * 13}
    r = http.post("/v1/underapprox", json=body)
    assert "options.input_spacing" in _fields(r) and f"{3 ** 13:,}" in r.json()["message"]


# --- 11-12: retention, redirects and auth ----------------------------------------------------

def test_11_jobs_and_systems_are_bounded_and_systems_can_be_deleted(http: httpx.Client) -> None:
    ids = []
    for i in range(5):                               # max_jobs = 4
        ids.append(http.post("/v1/jobs", json=di_request("chance") | {"x0": [0.1, 0.9 - 0.01 * i]}).json()["id"])
        wait_for(lambda: http.get(f"/v1/jobs/{ids[-1]}").json()["status"] == "succeeded", 20.0)
    assert http.get(f"/v1/jobs/{ids[0]}").status_code == 404 and http.get(f"/v1/jobs/{ids[-1]}").status_code == 200
    systems = [copy.deepcopy(DI["system"]) for _ in range(3)]
    for k, sysm in enumerate(systems):
        sysm["disturbance"]["cov"][0][0] = 0.01 + 0.001 * k
    first, second = (http.post("/v1/systems", json=sysm).json()["id"] for sysm in systems[:2])
    assert http.post("/v1/systems", json=systems[2]).status_code == 507      # max_systems = 2
    assert http.delete(f"/v1/systems/{first}").status_code == 204
    assert http.get(f"/v1/systems/{first}").status_code == 404
    assert http.post("/v1/systems", json=systems[2]).status_code == 201
    for sid in (second, http.post("/v1/systems", json=systems[2]).json()["id"]):
        http.delete(f"/v1/systems/{sid}")


def test_12_no_host_built_redirects_and_auth_only_when_on(server: LiveServer, tmp_path: Path) -> None:
    r = httpx.post(server.url + "/underapprox/", json=di_request("chance"), headers={"Host": "evil.example"})
    assert r.status_code == 200 and "location" not in r.headers
    assert "securitySchemes" not in httpx.get(server.url + "/openapi.json").json().get("components", {})
    (tmp_path / "token").write_text("s3cret\n")
    with ServerProcess(tmp_path, "--workers", "1", "--token-file", str(tmp_path / "token")) as s:
        assert "s3cret" not in " ".join(psutil.Process(s.proc.pid).cmdline())
        for scheme in ("Bearer", "bearer", "BEARER"):
            ok = httpx.post(s.url + "/v1/underapprox", json=di_request("chance"),
                            headers={"Authorization": f"{scheme} s3cret"})
            assert ok.status_code == 200
        assert httpx.post(s.url + "/v1/underapprox", json=di_request("chance"),
                          headers={"Authorization": "Basic s3cret"}).status_code == 401
        doc = httpx.get(s.url + "/openapi.json").json()
        assert doc["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
