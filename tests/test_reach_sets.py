"""Stochastic reach sets against independent computations.

Every vertex's plan and the blended plan of random hull points are checked by a
plain Monte Carlo simulation written here (numpy only, the sets' own inequalities);
the double-integrator set is checked against the DP super-level set {V* >= theta}
(open loop <= closed loop); the chance set lies inside the FTBU set up to the ray
resolution; a slice that misses S gives an empty set.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.client import Client, blend_plan
from service.testing.servers import LiveServer
from worker import Box, Options, Polytope, Problem, solve
from worker.engine import reach
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.reference import as_request, cwh, double_integrator
from worker.tasks.payloads import PROBLEM_FIELDS, Reach
from worker.tasks.reach import response

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

THETA_CWH = 0.8
THETA_DI = 0.4
SLICE = reach.coordinate_slice(4, {2: 0.0, 3: 0.0})     # vx = vy = 0
MC_SAMPLES = 20_000


def _inside(s: Box | Polytope, x: np.ndarray) -> np.ndarray:
    if isinstance(s, Box):
        return np.all((x >= s.lower) & (x <= s.upper), axis=1)
    return np.all(x @ np.asarray(s.H).T <= np.asarray(s.g), axis=1)


def mc(problem: Problem, x0: Any, U: Any, samples: int = MC_SAMPLES, seed: int = 1) -> tuple[float, float]:
    """Plain Monte Carlo of P(x_k in K_k, k = 1..N) under the open-loop plan U: (estimate, std error)."""
    rng = np.random.default_rng(seed)
    U = np.asarray(U, float)
    d = problem.system.disturbance
    L = np.linalg.cholesky(d.cov + 1e-300 * np.eye(d.cov.shape[0]))
    x = np.tile(np.asarray(x0, float), (samples, 1))
    ok = np.ones(samples, bool)
    for k in range(problem.horizon):
        w = d.mean + rng.standard_normal((samples, d.cov.shape[0])) @ L.T
        x = x @ problem.As[k].T + U[k] @ problem.Bs[k].T + w
        ok &= _inside(problem.tube[k], x)
    p = ok.mean()
    return float(p), float(np.sqrt(max(p * (1 - p), 1e-12) / samples))


@pytest.fixture(scope="module")
def cwh_ftbu() -> reach.ReachSet:
    return reach.reach_set(cwh(), THETA_CWH, *SLICE, directions=20, method="ftbu", options=Options(tolerance=5e-3))


@pytest.fixture(scope="module")
def cwh_chance() -> reach.ReachSet:
    return reach.reach_set(cwh(), THETA_CWH, *SLICE, directions=20, method="chance")


@pytest.fixture(scope="module")
def di_ftbu() -> reach.ReachSet:
    return reach.reach_set(double_integrator(), THETA_DI, directions=12, options=Options(tolerance=5e-3))


def _random_hull_points(rs: reach.ReachSet, count: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    V = np.array([v.x0 for v in rs.vertices])
    return rng.dirichlet(np.full(len(V), 0.3), size=count) @ V


# --- the construction ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cwh_ftbu", "cwh_chance", "di_ftbu"])
def test_every_vertex_plan_succeeds_with_the_threshold(name: str, request: pytest.FixtureRequest) -> None:
    rs = request.getfixturevalue(name)
    problem = cwh() if name.startswith("cwh") else double_integrator()
    assert rs.status == "ok" and len(rs.vertices) == rs.directions
    for v in rs.vertices:
        assert v.lower_bound >= rs.threshold
        assert problem.input_feasible(v.input_sequence)
        p, se = mc(problem, v.x0, v.input_sequence)
        assert p >= rs.threshold - 4 * se, (v.x0, p, se)
        assert v.lower_bound <= p + 4 * se + 1e-3            # a lower bound, not an overestimate


@pytest.mark.parametrize("name", ["cwh_ftbu", "di_ftbu"])
def test_blended_plans_of_hull_points_succeed(name: str, request: pytest.FixtureRequest) -> None:
    rs = request.getfixturevalue(name)
    problem = cwh() if name.startswith("cwh") else double_integrator()
    body = response(rs)
    H, g = np.array(body["polytope"]["H"]), np.array(body["polytope"]["g"])
    for x in _random_hull_points(rs, 6):
        assert np.all(H @ x <= g + 1e-9)
        U = blend_plan(body, x)
        assert problem.input_feasible(np.array(U))
        p, se = mc(problem, x, U, seed=5)
        assert p >= rs.threshold - 4 * se, (x, p, se)


def test_blend_of_a_vertex_is_its_plan_and_outside_points_are_refused(cwh_ftbu: reach.ReachSet) -> None:
    body = response(cwh_ftbu)
    v = cwh_ftbu.vertices[3]
    assert np.allclose(blend_plan(body, v.x0), v.input_sequence, atol=1e-6)
    with pytest.raises(ValueError, match="not in the reach set"):
        blend_plan(body, cwh_ftbu.anchor.x0 + np.array([0.0, 5.0, 0.0, 0.0]))


def test_chance_set_lies_inside_the_ftbu_set(cwh_ftbu: reach.ReachSet, cwh_chance: reach.ReachSet) -> None:
    assert cwh_ftbu.volume >= cwh_chance.volume * (1 - 1e-9)
    slack = 2 * reach.RESOLUTION * 3.0       # two ray resolutions of the longest ray (S's slice is 2 x 4 wide)
    for v in cwh_chance.vertices:
        assert np.all(cwh_ftbu.H @ v.x0 <= cwh_ftbu.g + slack)


def test_double_integrator_set_lies_in_the_dp_super_level_set(di_ftbu: reach.ReachSet) -> None:
    problem = double_integrator()
    points = np.vstack([[v.x0 for v in di_ftbu.vertices], _random_hull_points(di_ftbu, 20)])
    dp = solve(problem, points, "dp", Options(grid_spacing=0.01, input_spacing=0.05))
    V = np.array([r.value for r in dp.results])
    assert np.all(V >= THETA_DI - 0.01), V.min()             # grid DP error about 0.005
    bounds = np.array([v.lower_bound for v in di_ftbu.vertices])
    assert np.all(bounds <= V[:len(bounds)] + 0.01)          # open loop <= closed loop


def _monotone_chain_area(P: np.ndarray) -> float:
    """Area of the convex hull of 2-D points (Andrew's monotone chain + the shoelace formula)."""
    pts = sorted(map(tuple, P))

    def half(points: list) -> list:
        out: list = []
        for p in points:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(p)
        return out[:-1]

    ring = np.array(half(pts) + half(pts[::-1]))
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def test_polytope_lies_in_the_slice_and_volume_is_the_polygon_area(cwh_ftbu: reach.ReachSet) -> None:
    assert np.allclose(np.array([v.x0[2:] for v in cwh_ftbu.vertices]), 0.0)
    assert np.allclose(cwh_ftbu.E, SLICE[0]) and np.allclose(cwh_ftbu.f, SLICE[1])
    area = _monotone_chain_area(np.array([v.x0[:2] for v in cwh_ftbu.vertices]))
    assert cwh_ftbu.volume == pytest.approx(area, rel=1e-9)


def test_slice_that_misses_the_safe_set_gives_an_empty_set() -> None:
    E, f = reach.coordinate_slice(4, {2: 0.7, 3: 0.0})        # |vx| <= 0.5 in S
    rs = reach.reach_set(cwh(), THETA_CWH, E, f, directions=8, method="chance")
    assert rs.status == "empty" and rs.vertices == [] and rs.anchor is None and rs.H is None
    assert "does not meet the safe set" in (rs.message or "")


def test_unreachable_threshold_gives_an_empty_set_with_the_best_anchor() -> None:
    rs = reach.reach_set(cwh(), 0.95, *SLICE, directions=8, method="chance")   # the best is about 0.866
    assert rs.status == "empty" and rs.vertices == [] and rs.anchor is not None
    assert rs.anchor.lower_bound < 0.95


def test_time_limit_returns_the_vertices_found_so_far_still_certified() -> None:
    problem = double_integrator()
    rs = reach.reach_set(problem, THETA_DI, directions=256, options=Options(time_limit_s=0.5, tolerance=5e-3))
    assert rs.status == "time_limit"
    for v in rs.vertices:
        assert v.lower_bound >= THETA_DI
        p, se = mc(problem, v.x0, v.input_sequence, samples=5000)
        assert p >= THETA_DI - 4 * se


# --- the pieces ------------------------------------------------------------------------------------


def test_hull_in_one_dimension_is_an_interval() -> None:
    problem = double_integrator()
    fr = reach.frame(problem, [[0.0, 1.0]], [0.2])             # x2 = 0.2: a segment of x1
    H, g, vol = reach.hull(fr, np.array([[-0.3, 0.2], [0.5, 0.2], [0.1, 0.2]]))
    assert vol == pytest.approx(0.8)
    inside = np.array([[0.0, 0.2], [0.5, 0.2], [-0.3, 0.2]])
    assert np.all(inside @ H.T <= g + 1e-12)
    assert not np.all(np.array([0.6, 0.2]) @ H.T <= g + 1e-12)


def test_degenerate_hull_has_volume_zero_and_keeps_its_segment() -> None:
    fr = reach.frame(double_integrator())
    pts = np.array([[0.0, 0.0], [0.2, 0.1], [0.4, 0.2]])       # collinear
    H, g, vol = reach.hull(fr, pts)
    assert vol == 0.0
    assert np.all(pts @ H.T <= g + 1e-9)
    assert not np.all(np.array([0.2, 0.0]) @ H.T <= g + 1e-9)  # off the segment
    assert not np.all(np.array([0.6, 0.3]) @ H.T <= g + 1e-9)  # past its end


@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=3, max_size=30),
       st.floats(0.0, 2 * np.pi))
@settings(max_examples=60, deadline=None)
def test_hull_contains_its_points_and_has_the_monotone_chain_area(points: list, angle: float) -> None:
    """Any planar point cloud, embedded in the CWH slice vx = vy = 0 (rotated by ``angle``)."""
    fr = reach.frame(cwh(), *SLICE)
    P = np.array(points)
    R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    X = np.hstack([P @ R.T, np.zeros((len(P), 2))])
    H, g, vol = reach.hull(fr, X)
    assert np.all(X @ H.T <= g + 1e-9)
    area = _monotone_chain_area(P) if len({tuple(p) for p in points}) >= 3 else 0.0
    assert vol == pytest.approx(area, abs=1e-9)
    far = np.hstack([3.0 * R[:, :1].T, np.zeros((1, 2))])       # beyond every point of [-1, 1]^2
    assert not np.all(far @ H.T <= g + 1e-9)


def test_square_hull_area() -> None:
    fr = reach.frame(double_integrator())
    _, _, vol = reach.hull(fr, np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float))
    assert vol == pytest.approx(1.0)


def test_directions_are_spread_evenly_in_the_slice() -> None:
    fr = reach.frame(cwh(), *SLICE)
    D = reach.directions_for(fr, 8)
    assert np.allclose(D[:, 2:], 0.0) and np.allclose(np.linalg.norm(D, axis=1), 1.0)
    angles = np.sort(np.mod(np.arctan2(D[:, 1], D[:, 0]), 2 * np.pi))
    assert np.allclose(np.diff(angles), 2 * np.pi / 8)
    fr3 = reach.frame(cwh(), [[0, 0, 0, 1.0]], [0.0])          # a 3-D slice: low-discrepancy sphere points
    D3 = reach.directions_for(fr3, 50)
    assert np.allclose(D3[:, 3], 0.0) and np.allclose(np.linalg.norm(D3, axis=1), 1.0)
    assert np.abs(D3.mean(axis=0)).max() < 0.15                # spread around, not bunched


@pytest.mark.parametrize(("directions", "loc"), [
    ([[1.0, 0.0, 1.0, 0.0]], "directions[0]"),                 # leaves the slice vx = 0
    ([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], "directions[1]"),
    (2, "directions"),                                         # fewer than d + 1 = 3
])
def test_bad_directions_are_refused_naming_the_field(directions: Any, loc: str) -> None:
    with pytest.raises(InvalidProblem) as info:
        reach.directions_for(reach.frame(cwh(), *SLICE), directions)
    assert info.value.loc == loc


def test_inconsistent_slice_is_refused() -> None:
    with pytest.raises(InvalidProblem) as info:
        reach.frame(cwh(), [[1.0, 0, 0, 0], [2.0, 0, 0, 0]], [0.0, 1.0])
    assert info.value.loc == "slice.f"
    with pytest.raises(InvalidProblem) as info:
        reach.reach_set(cwh(), 1.0, *SLICE)
    assert info.value.loc == "threshold"


# --- the service: the endpoint, jobs, the blended plan certified, batches split, Dask -------------

DI_REACH = as_request(double_integrator())


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("reach"), workers=2) as srv:
        yield srv


def test_endpoint_answers_a_set_whose_blended_plans_the_service_certifies(server: LiveServer) -> None:
    with Client(server.url, timeout=120) as client:
        rs = client.reach_set({**DI_REACH, "threshold": THETA_DI, "directions": 10, "options": {"tolerance": 5e-3}})
        assert rs.status == "ok" and len(rs.vertices) == 10 and rs.polytope is not None and rs.volume > 1.0
        assert rs.vertex_confidence == pytest.approx(1 - 0.01 / 10)
        V = np.array([v.x0 for v in rs.vertices])
        x = np.random.default_rng(0).dirichlet(np.ones(10), size=3) @ V
        for point in x:
            U = blend_plan(rs, point)
            answer = client.underapprox({**DI_REACH, "x0": point.tolist(), "input_sequence": U, "method": "ftbu"})
            assert answer.results[0].lower_bound >= THETA_DI


@pytest.mark.parametrize(("change", "field"), [
    ({"threshold": 1.0}, "threshold"),
    ({"threshold": 0.0}, "threshold"),
    ({"directions": 1}, "directions"),
    ({"directions": [[1.0, 0.0], [0.0, 0.0]]}, "directions[1]"),
    ({"directions": [[1.0, 0.0, 0.0]]}, "directions[0]"),
    ({"slice": {"E": [[1.0, 0.0, 0.0]], "f": [0.0]}}, "slice.E[0]"),
    ({"slice": {"E": [[1.0, 0.0]], "f": [0.0, 1.0]}}, "slice.f"),
    ({"slice": {"E": [[1.0, 0.0], [2.0, 0.0]], "f": [0.0, 1.0]}}, "slice.f"),
    ({"directions": [[1.0, 0.0]], "slice": {"E": [[1.0, 0.0]], "f": [0.0]}}, "directions[0]"),
    ({"method": "dp"}, "method"),
])
def test_bad_reach_requests_are_422_naming_the_field(server: LiveServer, change: dict, field: str) -> None:
    r = httpx.post(server.url + "/v1/reach_sets", json={**DI_REACH, "threshold": 0.4, **change})
    assert r.status_code == 422, r.text
    assert field in [d["field"] for d in r.json()["detail"]], r.json()


def test_reach_set_job_reports_progress_and_its_result(server: LiveServer) -> None:
    with Client(server.url, timeout=60) as client:
        job = client.submit_job({**DI_REACH, "kind": "reach_set", "threshold": 0.2, "directions": 8,
                                 "method": "chance"})
        done = client.wait_job(job.id, timeout=60)
        assert done.status == "succeeded" and done.kind == "reach_set" and done.progress == 1.0
        assert done.result is not None and done.result.status == "ok" and len(done.result.vertices) == 8
        empty = client.submit_job({**DI_REACH, "kind": "reach_set", "threshold": 0.4, "method": "chance",
                                   "slice": {"E": [[1.0, 0.0]], "f": [3.0]}})       # x1 = 3 misses S
        result = client.wait_job(empty.id, timeout=60).result
        assert result is not None and result.status == "empty" and result.vertices == []


def test_large_batch_is_split_across_the_pool_with_results_in_order(server: LiveServer) -> None:
    axis = np.linspace(-0.95, 0.95, 12)
    X = [[a, b] for a in axis for b in axis]
    r = httpx.post(server.url + "/v1/underapprox", json={**DI_REACH, "x0": X, "method": "chance"}, timeout=120)
    assert r.status_code == 200
    results = r.json()["results"]
    assert [res["x0"] for res in results] == X
    alone = solve(double_integrator(), np.array(X[::29]), "chance").results    # Boole's bound is deterministic
    assert [res["lower_bound"] for res in results[::29]] == pytest.approx([a.lower_bound for a in alone], abs=1e-12)


def test_rays_run_on_a_dask_cluster() -> None:
    from distributed import LocalCluster

    from service.app import lanes
    from service.fanout import Route, reach_set
    from service.scheduler import BULK
    from service.settings import Settings
    from worker.execution.dask_cluster import DaskExecutor

    payload = Reach({k: DI_REACH.get(k) for k in PROBLEM_FIELDS}, 0.4, "chance", {**Options().__dict__,
                    "time_limit_s": 60.0}, directions=6, seconds=60.0)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        ex = lanes(Settings(), DaskExecutor(cluster.scheduler_address))
        ex.start()
        try:
            got = reach_set(ex, Route(10.0, 0.25, BULK, "test"), payload, "dask-reach").future.result(timeout=120)
        finally:
            ex.shutdown()
        got = got.body
    here = reach.reach_set(double_integrator(), 0.4, directions=6, method="chance")
    assert got["status"] == "ok" and len(got["vertices"]) == 6
    # the same rays; each search starts from the ray before it in its group (a different one on the
    # cluster than in turn here), so the vertices agree to the search's resolution, not bit for bit
    scale = 2.0 * reach.RESOLUTION * 2.0 * np.sqrt(2.0)          # twice the resolution of the longest ray in S
    assert np.allclose([v["x0"] for v in got["vertices"]], [v.x0 for v in here.vertices], atol=scale)
    assert got["volume"] == pytest.approx(here.volume, rel=0.01)


def test_time_limit_over_http_returns_a_smaller_certified_hull(server: LiveServer) -> None:
    problem = cwh()
    body = as_request(problem, threshold=THETA_CWH, slice={"E": SLICE[0].tolist(), "f": SLICE[1].tolist()},
                      directions=1024, options={"time_limit_s": 0.5, "tolerance": 5e-3})   # ~150 s of rays
    r = httpx.post(server.url + "/v1/reach_sets", json=body, timeout=60)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["status"] == "time_limit" and len(out["vertices"]) < 1024
    for v in out["vertices"]:
        p, se = mc(problem, v["x0"], v["input_sequence"], samples=5000)
        assert v["lower_bound"] >= THETA_CWH and p >= THETA_CWH - 4 * se
