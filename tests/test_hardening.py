"""Hardening (issue 10): each test reproduces one way a request could hurt the service, against a live
server (uvicorn on loopback, the real process pool), and checks it is now refused or bounded."""

from __future__ import annotations

import copy
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.service_support import LiveServer, ServerProcess, di_request
from worker.engine.cache import ByteCache

MEMORY_MB = 512


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("hardening"), workers=2, worker_memory_mb=MEMORY_MB,
                    max_result_mb=4.0) as s:
        yield s


@pytest.fixture(scope="module")
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def _fields(response: httpx.Response) -> list[str]:
    assert response.status_code == 422, (response.status_code, response.text[:500])
    return [d["field"] for d in response.json()["detail"]]


def big_system(n: int, m: int, horizon: int) -> dict[str, Any]:
    """A random stable-ish n-state, m-input system with box sets (the size of the issue's examples)."""
    rng = np.random.default_rng(0)
    A = 0.9 * np.eye(n) + 0.01 * rng.standard_normal((n, n))
    return {"system": {"A": A.round(4).tolist(), "B": (0.1 * rng.standard_normal((n, m))).round(4).tolist(),
                       "disturbance": {"type": "gaussian", "mean": [0.0] * n, "cov": (0.01 * np.eye(n)).tolist()}},
            "horizon": horizon, "input_set": {"lower": [-1.0] * m, "upper": [1.0] * m},
            "safe_set": {"lower": [-10.0] * n, "upper": [10.0] * n},
            "target_set": {"lower": [-5.0] * n, "upper": [5.0] * n}, "x0": [0.0] * n, "method": "ftbu"}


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


# --- 4-5: the event loop and connections -----------------------------------------------------

def _healthz_worst(url: str, busy: Callable[[], Any], probes: float = 3.0) -> tuple[float, list[Any]]:
    """Worst /healthz latency (s) while ``busy`` runs three times at once in threads; their results."""
    out: list[Any] = []
    threads = [threading.Thread(target=lambda: out.append(busy())) for _ in range(3)]
    for t in threads:
        t.start()
    worst, end = 0.0, time.monotonic() + probes
    with httpx.Client(base_url=url, timeout=30) as probe:
        while time.monotonic() < end and any(t.is_alive() for t in threads) or worst == 0.0:
            t0 = time.monotonic()
            assert probe.get("/healthz").status_code == 200
            worst = max(worst, time.monotonic() - t0)
            time.sleep(0.05)
    for t in threads:
        t.join()
    return worst, out


def test_4_a_huge_malformed_body_neither_blocks_the_loop_nor_answers_megabytes(server: LiveServer) -> None:
    """x0 = [["a","b"]] * 200000 (2.4 MB) took 11.6 s and returned 51 MB; three at once stalled /healthz 19.8 s."""
    body = json.dumps(di_request("chance") | {"x0": [["a", "b"]] * 200_000})

    def post() -> httpx.Response:
        return httpx.post(server.url + "/v1/underapprox", content=body, headers={"content-type": "application/json"},
                          timeout=60)
    worst, answers = _healthz_worst(server.url, post)
    assert worst < 2.0          # was 19.8 s; ~0.2 s on an idle machine (bench/reliability.py)
    for r in answers:
        assert r.status_code == 422 and len(r.content) < 20_000 and len(r.json()["detail"]) <= 50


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


class _LimitedServer(ServerProcess):
    """``python -m service`` with a low open-file limit (as a small container has)."""

    def __init__(self, data_dir: Path, nofile: int, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__(data_dir, *args, env=env)
        self.cmd = ["prlimit", f"--nofile={nofile}:{nofile}", *self.cmd]


def test_5_idle_partial_connections_do_not_take_the_service_down(tmp_path: Path) -> None:
    """20,400 sockets that sent part of a request head and went silent took the service down."""
    with _LimitedServer(tmp_path, 700, "--workers", "1", env={"REACHAVOID_HEADER_TIMEOUT_S": "2"}) as s:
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
