"""Sampled trajectories (``worker.engine.trajectories``, ``POST /v1/trajectories``): the runs follow the
dynamics, their safe fraction agrees with the independent Monte Carlo checks (open loop and the saturated
closed loop), and bad requests are 422s naming the field."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.client import Client
from service.settings import Settings
from service.testing.servers import DI, InlineExecutor, LiveServer
from worker.engine.estimators.montecarlo import monte_carlo
from worker.engine.model.reference import X1, double_integrator
from worker.engine.solvers.affine import Policy, closed_loop_monte_carlo, open_loop
from worker.engine.trajectories import sample_trajectories

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

# a feasible plan for the double integrator from x1 (the optimal one is about u_0..u_8 = -1, u_9 = 0.76)
PLAN = np.array([[-1.0]] * 9 + [[0.76]])


def _within(p: float, q: float, samples: int, sigmas: float = 4.5) -> bool:
    se = np.sqrt(max(p * (1 - p), 1e-4) / samples)
    return abs(p - q) <= sigmas * se


def test_runs_follow_the_dynamics_and_the_sets() -> None:
    problem = double_integrator()
    runs = sample_trajectories(problem, X1, open_loop(PLAN, 2), 50, seed=3)
    A, B = problem.As[0], problem.Bs[0]
    x = X1.copy()
    for k in range(problem.horizon):           # the nominal path: w = 0 (the mean)
        x = A @ x + B @ PLAN[k]
        assert np.allclose(runs.nominal[k + 1], x)
    assert np.allclose(runs.states[:, 0], X1)
    w = runs.states[:, 1:] - runs.states[:, :-1] @ A.T - PLAN @ B.T     # the drawn disturbances
    assert 0.05 < w.std() < 0.2                                        # w ~ N(0, 0.01 I)
    inside = np.all(np.abs(runs.states[:, 1:-1]) <= 1.0, axis=(1, 2)) & np.all(np.abs(runs.states[:, -1]) <= 0.5,
                                                                                   axis=1)
    assert np.array_equal(runs.safe, inside)


def test_open_loop_safe_fraction_matches_monte_carlo() -> None:
    problem = double_integrator()
    runs = sample_trajectories(problem, X1, open_loop(PLAN, 2), 20_000, seed=5)
    mc = monte_carlo(problem, X1, PLAN, 200_000, seed=6)
    assert _within(float(runs.safe.mean()), mc.probability, 20_000)


def test_saturated_feedback_matches_the_closed_loop_check() -> None:
    problem = double_integrator()
    N, n = problem.horizon, problem.n
    feedback = np.zeros((N, N * n))
    for k in range(1, N):                      # u_k reacts to the last innovation (and saturates often)
        feedback[k, (k - 1) * n:k * n] = [-3.0, -6.0]
    policy = Policy(PLAN, feedback)
    runs = sample_trajectories(problem, X1, policy, 20_000, seed=7)
    mc = closed_loop_monte_carlo(problem, X1, policy, 100_000, seed=8)
    p = float(runs.safe.mean())
    assert 0.05 < p < 0.95 and _within(p, mc.probability, 20_000)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(data_dir=tmp_path, max_trajectories=500), executor=InlineExecutor())) as c:
        yield c


def _body(**fields: Any) -> dict[str, Any]:
    body = {k: v for k, v in DI.items() if k != "method"}
    return body | {"input_sequence": PLAN.tolist(), "samples": 40} | fields


def _fields(response: Any) -> list[str]:
    assert response.status_code == 422, response.text
    return [d["field"] for d in response.json()["detail"]]


def test_endpoint_returns_the_requested_coordinates(client: TestClient) -> None:
    r = client.post("/v1/trajectories", json=_body(coordinates=[1], seed=2))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["coordinates"] == [1]
    assert np.asarray(out["trajectories"]).shape == (40, 11, 1) and np.asarray(out["nominal"]).shape == (11, 1)
    runs = sample_trajectories(double_integrator(), X1, open_loop(PLAN, 2), 40, seed=2)
    assert np.allclose(np.asarray(out["trajectories"])[:, :, 0], runs.states[:, :, 1])
    assert out["safe"] == runs.safe.tolist() and out["safe_fraction"] == pytest.approx(runs.safe.mean())


def test_endpoint_names_the_field_at_fault(client: TestClient) -> None:
    assert _fields(client.post("/v1/trajectories", json=_body(samples=501))) == ["samples"]
    assert _fields(client.post("/v1/trajectories", json=_body(coordinates=[0, 2]))) == ["coordinates[1]"]
    assert _fields(client.post("/v1/trajectories", json=_body(coordinates=[1, 1]))) == ["coordinates"]
    assert _fields(client.post("/v1/trajectories", json=_body(input_sequence=None))) == ["input_sequence"]
    assert _fields(client.post("/v1/trajectories", json=_body(input_sequence=[[2.0]] * 10))) == ["input_sequence"]
    policy = {"offsets": PLAN.tolist(), "feedback": np.zeros((10, 20)).tolist()}
    assert _fields(client.post("/v1/trajectories", json=_body(policy=policy))) == ["policy"]    # both given
    noncausal = np.zeros((10, 20))
    noncausal[3, 6] = 1.0                      # u_3 from e_3: not yet observed
    bad = {"offsets": PLAN.tolist(), "feedback": noncausal.tolist()}
    assert _fields(client.post("/v1/trajectories", json=_body(input_sequence=None, policy=bad))) == [
        "policy.feedback[3]"]
    short = {"offsets": PLAN.tolist()[:9], "feedback": np.zeros((10, 20)).tolist()}
    assert _fields(client.post("/v1/trajectories", json=_body(input_sequence=None, policy=short))) == [
        "policy.offsets"]
    assert client.post("/v1/trajectories", json=_body(input_sequence=None, policy=policy)).status_code == 200


def test_live_runs_of_a_certified_plan_agree_with_its_numbers(tmp_path: Path) -> None:
    """Through a real server and the client: the plan ftbu certifies, simulated by a worker."""
    with LiveServer(tmp_path, workers=1) as server, Client(server.url, timeout=60) as client:
        result = client.underapprox(DI).results[0]
        body = {k: v for k, v in DI.items() if k != "method"} | {"input_sequence": result.input_sequence,
                                                                  "samples": 2000, "seed": 9}
        runs = client.trajectories(body)
    assert runs.coordinates == [0, 1] and len(runs.trajectories) == 2000 and len(runs.safe) == 2000
    assert result.lower_bound is not None and result.estimate is not None
    assert _within(runs.safe_fraction, result.estimate, 2000)
    assert result.lower_bound <= runs.safe_fraction + 4.5 * np.sqrt(0.25 / 2000)
    assert runs.timing.total_s >= runs.timing.simulate_s > 0
