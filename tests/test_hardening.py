"""Hardening (issue 10): each test reproduces one way a request could hurt the service, against a live
server (uvicorn on loopback, the real process pool), and checks it is now refused or bounded."""

from __future__ import annotations

import copy
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from tests.service_support import LiveServer, di_request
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
