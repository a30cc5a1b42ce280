"""Reliability: malformed payloads (hypothesis) are 422s with a message, never a 500 or a hang; a burst of
10x the capacity against a live server (accepted requests complete, the rest get 503 + Retry-After, memory
bounded, /healthz responsive); numerical edge cases keep honest bounds (checked by Monte Carlo) and never
NaN or infinity.  Worker and service crashes are covered by ``test_service_live.py``
(``test_worker_killed_mid_job_fails_only_that_job``), ``test_service_restart.py`` and ``test_dask.py``."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from service.app import create_app
from service.settings import Settings
from service.testing.cases import PATHS, STRUCTURAL
from service.testing.servers import DI, X40, InlineExecutor, LiveServer, di_request, timed_request, with_value
from worker.tasks.query import build_problem
from worker.testing.independent import brute_monte_carlo

_LOOSE = {"ftbu": {"tolerance": 5e-3}, "chance": {}}     # chance (Boole's bound) has no sampling tolerance


@pytest.fixture(scope="module")
def api(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The app in process, computing inline, with modest limits."""
    limits = Settings(data_dir=tmp_path_factory.mktemp("rel"), max_horizon=50, max_time_limit_s=30.0,
                      max_dim=20, max_batch=8)
    with TestClient(create_app(limits, executor=InlineExecutor())) as c:
        yield c


def _post(api: TestClient, body: Any, method: str = "chance") -> httpx.Response:
    """POST a body as raw JSON text (``NaN`` and ``Infinity`` tokens allowed, as a careless client sends)."""
    if isinstance(body, dict):
        body = {"method": method, **body} if "method" not in body else body
    return api.post("/v1/underapprox", content=json.dumps(body), headers={"content-type": "application/json"})


def _strict(text: str) -> Any:
    """Parse JSON, failing on NaN or infinity."""
    def bad(token: str) -> None:
        raise AssertionError(f"{token} in a response")
    return json.loads(text, parse_constant=bad)


def _is_422(response: httpx.Response) -> dict[str, Any]:
    assert response.status_code == 422, (response.status_code, response.text)
    body = _strict(response.text)
    assert body["code"] == "validation_error" and body["message"] and "Traceback" not in response.text
    return body


# --- malformed payloads ----------------------------------------------------------------------

BAD_NUMBERS = st.sampled_from([math.nan, math.inf, -math.inf, "1.0", True, False, None, [1.0], {"a": 1}])
@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(PATHS), value=BAD_NUMBERS)
def test_a_bad_number_anywhere_is_a_422(api: TestClient, path: tuple, value: Any) -> None:
    if path == ("horizon",) and value in (True, False):
        value = "ten"
    if value is None and path[-2:-1] in (("lower",), ("upper",)):   # None is an unbounded side of a box: valid
        return
    body = _is_422(_post(api, with_value(DI, path, value)))
    fields = [d["field"] for d in body["detail"]]
    assert any(f.startswith(path[0]) for f in fields), (path, fields)


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(path=st.sampled_from(PATHS[:-1]), magnitude=st.sampled_from([1e308, -1e308, 1e200, 1e-308]))
def test_extreme_finite_numbers_are_answered_or_rejected_never_500(api: TestClient, path: tuple,
                                                                    magnitude: float) -> None:
    response = _post(api, with_value(DI, path, magnitude))
    assert response.status_code in (200, 422), response.text
    body = _strict(response.text)
    if response.status_code == 200:
        for res in body["results"]:
            assert 0.0 <= res["lower_bound"] <= 1.0


@pytest.mark.parametrize("case", list(STRUCTURAL))
def test_malformed_structure_is_a_422_with_a_message(api: TestClient, case: str) -> None:
    t0 = time.monotonic()
    _is_422(_post(api, STRUCTURAL[case](di_request("chance"))))
    assert time.monotonic() - t0 < 5


def test_unparseable_json_is_a_client_error(api: TestClient) -> None:
    for raw in (b"{", b"[1, 2", b"nul", b'{"x0": [0.1, 0.9]'):
        response = api.post("/v1/underapprox", content=raw, headers={"content-type": "application/json"})
        assert response.status_code == 422, response.text
        assert "Traceback" not in response.text


@pytest.mark.slow
def test_unbounded_polytopes_are_valid_for_ftbu_and_chance_not_dp(api: TestClient) -> None:
    slab = {"H": [[1.0, 0.0], [-1.0, 0.0]], "g": [1.0, 1.0]}           # |x1| <= 1, x2 free
    half_open = {"lower": [-0.5, None], "upper": [0.5, None]}
    for method in ("chance", "ftbu"):
        body = di_request(method, **_LOOSE[method]) | {"safe_set": slab, "target_set": half_open}
        response = _post(api, body)
        assert response.status_code == 200, response.text
        (res,) = _strict(response.text)["results"]
        assert 0.0 < res["lower_bound"] <= 1.0
    body = _is_422(_post(api, di_request("dp") | {"safe_set": slab}))
    assert "bounded" in body["message"] and body["detail"][0]["field"] == "safe_set"


# --- numerical edge cases --------------------------------------------------------------------


def _results(api: TestClient, body: dict) -> list[dict[str, Any]]:
    response = _post(api, body)
    assert response.status_code == 200, response.text
    return _strict(response.text)["results"]


def _mc(body: dict, res: dict, samples: int = 200_000) -> tuple[float, float]:
    """Plain Monte Carlo written in the tests (not the engine's) of the returned plan."""
    return brute_monte_carlo(build_problem(body), np.asarray(res["x0"]), np.asarray(res["input_sequence"]), samples, 1)


def _honest(body: dict, res: dict) -> None:
    p, se = _mc(body, res)
    assert res["lower_bound"] <= p + 5 * se + 1e-3, (res["lower_bound"], p, se)


@pytest.mark.parametrize("method", ["chance", "ftbu"])
def test_probability_one(api: TestClient, method: str) -> None:
    body = di_request(method) | {"safe_set": {"lower": [-1e3, -1e3], "upper": [1e3, 1e3]},
                                 "target_set": {"lower": [-1e3, -1e3], "upper": [1e3, 1e3]}}
    (res,) = _results(api, body)
    assert 0.999 < res["lower_bound"] <= 1.0


@pytest.mark.parametrize("method", ["chance", "ftbu"])
def test_probability_zero(api: TestClient, method: str) -> None:
    far = di_request(method) | {"target_set": {"lower": [50.0, 50.0], "upper": [51.0, 51.0]},
                                "safe_set": {"lower": [-100.0, -100.0], "upper": [100.0, 100.0]}}
    outside = di_request(method) | {"x0": [5.0, 5.0]}                    # x0 outside the safe set
    for body in (far, outside):
        (res,) = _results(api, body)
        assert 0.0 <= res["lower_bound"] < 1e-6
        assert res["estimate"] is None or res["estimate"] < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("method", ["chance", "ftbu"])
def test_nearly_singular_covariance(api: TestClient, method: str) -> None:
    body = di_request(method, **_LOOSE[method])
    body["system"]["disturbance"]["cov"] = [[0.01, 0.01 * (1 - 1e-9)], [0.01 * (1 - 1e-9), 0.01]]
    (res,) = _results(api, body)
    assert 0.0 <= res["lower_bound"] <= 1.0
    _honest(body, res)


def test_tiny_probability_is_not_overstated(api: TestClient) -> None:
    """x+ = x + u + w, |u| <= 0.1, w ~ N(0, 0.01^2), one step from 0 into [0.16, 10]: P = Q(6) ~ 1e-9."""
    sigma = 0.01
    body = {"system": {"A": [[1.0]], "B": [[1.0]],
                       "disturbance": {"type": "gaussian", "mean": [0.0], "cov": [[sigma**2]]}},
            "horizon": 1, "input_set": {"lower": [-0.1], "upper": [0.1]},
            "safe_set": {"lower": [-10.0], "upper": [10.0]}, "target_set": {"lower": [0.16], "upper": [10.0]},
            "x0": [0.0]}
    truth = norm.sf(0.06 / sigma)
    for method in ("chance", "ftbu"):
        (res,) = _results(api, body | {"method": method})
        assert 0.0 <= res["lower_bound"] <= truth * (1 + 1e-6) + 1e-12, (method, res, truth)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["chance", "ftbu"])
def test_huge_state_magnitudes(api: TestClient, method: str) -> None:
    """The double integrator in units a million times smaller: the same probability (~0.43)."""
    s = 1e6
    body = di_request(method, **_LOOSE[method])
    body["system"]["B"] = [[0.005 * s], [0.1 * s]]
    body["system"]["disturbance"]["cov"] = [[0.01 * s * s, 0.0], [0.0, 0.01 * s * s]]
    for name in ("safe_set", "target_set"):
        body[name] = {k: [v * s for v in body[name][k]] for k in ("lower", "upper")}
    body["x0"] = [0.1 * s, 0.9 * s]
    (res,) = _results(api, body)
    (ref,) = _results(api, di_request(method, **_LOOSE[method]))
    assert abs(res["lower_bound"] - ref["lower_bound"]) < 0.02, (res, ref)
    _honest(body, res)


# --- overload --------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_burst_of_ten_times_the_capacity(tmp_path: Path) -> None:
    with LiveServer(tmp_path, workers=2, queue_size=2, retry_after_s=2) as server:
        capacity = server.app.state.compute.executor.capacity
        body = timed_request(1.0, x0=X40)
        proc = psutil.Process()

        async def burst() -> tuple[list[httpx.Response], list[float]]:
            limits = httpx.Limits(max_connections=20 * capacity)
            async with httpx.AsyncClient(base_url=server.url, timeout=120, limits=limits) as http:
                await http.post("/v1/underapprox", json=di_request("chance"))      # warm up
                rss0.append(proc.memory_info().rss)
                posts = [asyncio.create_task(http.post("/v1/underapprox", json=body)) for _ in range(10 * capacity)]
                health: list[float] = []
                while not all(p.done() for p in posts):
                    t0 = time.monotonic()
                    assert (await http.get("/healthz")).status_code == 200
                    health.append(time.monotonic() - t0)
                    await asyncio.sleep(0.05)
                return [p.result() for p in posts], health

        rss0: list[int] = []
        responses, health = asyncio.run(burst())
        rss1 = proc.memory_info().rss
    codes = [r.status_code for r in responses]
    assert set(codes) <= {200, 503}, codes
    accepted = [r for r in responses if r.status_code == 200]
    assert len(accepted) >= capacity
    assert codes.count(503) >= 5 * capacity
    for r in accepted:
        assert 0.99 < _strict(r.text)["results"][0]["lower_bound"] <= 1.0
    for r in responses:
        if r.status_code == 503:
            assert r.headers["retry-after"] == "2" and r.json()["code"] == "queue_full"
    assert max(health) < 1.0, max(health)
    assert rss1 - rss0[0] < 150 * 2**20, (rss0, rss1)
