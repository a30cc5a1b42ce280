"""Certifying a given closed-loop policy (method affine with ``policy``): tracking controllers and
innovation-form policies, against truths computed here.

* an LQR tracking gain around FTBU's plan on the double integrator and on CWH: the bound against a
  Monte Carlo of the saturated state-feedback loop written here (10^6 runs, its own clipping, its own
  square root of the covariance);
* coverage over seeds on a 1-D saturated tracking loop whose probability is exact (Gauss-Legendre
  propagation of the state's density with the controller in the loop, split where saturation starts);
* the tracking form's innovation form is exact wherever no input saturates;
* the API: both forms over HTTP through ``Client.certify_policy``, the 422s naming the field.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from worker import Box, Gaussian, Options, Problem, System, solve
from worker.engine.model.belief import Belief
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.reference import CWH_X0, X1, cwh, double_integrator
from worker.engine.solvers.affine import Policy, Tracking, draw_normals, given_policy, simulate
from worker.testing import exact
from worker.testing.planners import lqr_tracking

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


def _inside(s, x: np.ndarray) -> np.ndarray:
    if isinstance(s, Box):
        return np.all((x >= s.lower) & (x <= s.upper), axis=-1)
    return np.all(x @ s.H.T <= s.g, axis=-1)


def tracking_mc(problem: Problem, x0: np.ndarray, u_ref: np.ndarray, x_ref: np.ndarray, gain: np.ndarray,
                runs: int, seed: int, chunk: int = 250_000, cov: np.ndarray | None = None) -> tuple[float, float]:
    """The saturated loop u_k = clip(u_ref_k + K_k (x_k - x_ref_k)) simulated from the system as given; with
    ``cov``, from x_0 ~ N(x0, cov) (its own Cholesky factor), which must lie in the initial set."""
    rng = np.random.default_rng(seed)
    d = problem.system.disturbance
    vals, vecs = np.linalg.eigh(d.cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    A, B = np.asarray(problem.system.A, float), np.asarray(problem.system.B, float)
    lo, hi = problem.input_set.lower, problem.input_set.upper
    hits = 0
    for start in range(0, runs, chunk):
        size = min(chunk, runs - start)
        x = np.tile(x0, (size, 1))
        ok = np.ones(size, bool)
        if cov is not None:
            x = x + rng.standard_normal((size, len(x0))) @ np.linalg.cholesky(cov).T
            ok = _inside(problem.initial_set, x)
        for k in range(problem.horizon):
            u = np.clip(u_ref[k] + (x - x_ref[k]) @ gain[k].T, lo, hi)
            x = x @ A.T + u @ B.T + d.mean + rng.standard_normal((size, d.dim)) @ root.T
            ok &= _inside(problem.tube[k], x)
        hits += int(ok.sum())
    p = hits / runs
    return p, float(np.sqrt(p * (1 - p) / runs))


@pytest.mark.parametrize("name", ["double integrator", "cwh"])
def test_lqr_tracking_bound_against_an_independent_monte_carlo(name: str) -> None:
    problem, x0 = (double_integrator(), X1) if name == "double integrator" else (cwh(), CWH_X0)
    tr = lqr_tracking(problem, x0, 10.0)
    solve(problem, x0, "affine", Options(), policy=tr)              # compiled kernels loaded
    t0 = time.perf_counter()
    res = solve(problem, x0, "affine", Options(), policy=tr).results[0]
    elapsed = time.perf_counter() - t0
    p, se = tracking_mc(problem, x0, tr.u_ref, tr.x_ref, tr.gain, 1_000_000, 17)
    assert res.status == "checked" and res.bound_source == "saturated_mc"
    assert p - 0.01 <= res.lower_bound <= p + 4 * se, (res.lower_bound, p, se)
    assert elapsed < 2.0          # about 0.1-0.3 s idle; generous for a shared machine


def test_innovation_form_is_exact_without_saturation() -> None:
    """With an unbounded input set the tracking loop and its innovation form give the same
    trajectories (hit for hit on common draws), and the joint certificate applies to both."""
    base = double_integrator()
    problem = Problem(base.system, base.horizon, Box([-np.inf], [np.inf]), base.tube, base.initial_set)
    tr = lqr_tracking(base, X1, 10.0)
    tr = Tracking(tr.u_ref + 0.05, tr.x_ref + 0.01, tr.gain)       # a reference off the mean trajectory
    pol = tr.innovation_form(problem, X1)
    Z = draw_normals(problem, np.random.default_rng(3), 20_000)
    a, b = simulate(problem, X1, tr, Z), simulate(problem, X1, pol, Z)
    assert np.mean(a[0] != b[0]) < 1e-3 and a[0].mean() > 0.2         # rounding at a row's edge only
    assert np.array_equal(a[1], a[0])                                 # nothing can saturate
    res = solve(problem, X1, "affine", Options(), policy=tr).results[0]
    assert res.bound_source == "joint"
    p, se = tracking_mc(problem, X1, tr.u_ref, tr.x_ref, tr.gain, 400_000, 5)
    assert p - 0.01 <= res.lower_bound <= p + 4 * se


def test_returned_policy_recertified() -> None:
    """An optimized policy sent back as given: a bound for the same loop, below its Monte Carlo."""
    problem = cwh()
    opt = solve(problem, CWH_X0, "affine", Options()).results[0]
    pol = given_policy(problem, opt.policy)
    again = solve(problem, CWH_X0, "affine", Options(seed=3, mc_samples=200_000), policy=pol).results[0]
    assert again.status == "checked" and abs(again.lower_bound - opt.lower_bound) < 0.01
    assert again.lower_bound <= again.mc_estimate + 4 * again.mc_std_error


def _pull(H: np.ndarray, g: np.ndarray, c: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The radial pull of rows v toward the centre c into H u <= g (written here from docs/affine.md)."""
    t = np.max((v - c) @ H.T / (g - H @ c), axis=1, keepdims=True)
    u = np.where(t > 1.0, c + (v - c) / np.maximum(t, 1.0) * (1.0 - 1e-12), v)
    return np.where(np.all(u @ H.T <= g, axis=1, keepdims=True), u, c)


def test_tracking_with_a_polytope_input_set() -> None:
    """A triangle of inputs (saturation: the pull toward its Chebyshev centre), time-varying gains:
    the bound against a Monte Carlo with its own pull and its own centre (a linear program here)."""
    from scipy.optimize import linprog

    from worker import Polytope
    A = np.array([[1.0, 0.2], [-0.1, 0.95]])
    B = np.array([[0.1, 0.0], [0.05, 0.1]])
    H = np.array([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    g = np.array([0.6, 0.5, 0.5])
    system = System(A, B, Gaussian(np.zeros(2), np.array([[0.004, 0.001], [0.001, 0.003]])))
    N = 6
    problem = Problem.reach_avoid(system, N, Polytope(H, g), Box([-1.0, -1.0], [1.0, 1.0]),
                                  Box([-0.3, -0.3], [0.3, 0.3]))
    x0 = np.array([0.6, -0.4])
    rng = np.random.default_rng(4)
    tr = Tracking(rng.uniform(-0.3, 0.2, (N, 2)), np.linspace(x0, [0.0, 0.0], N),
                  -np.array([[[1.5, 0.3], [0.2, 1.2]]] * N) * rng.uniform(0.8, 1.5, (N, 1, 1)))
    res = solve(problem, x0, "affine", Options(), policy=tr).results[0]
    lp = linprog(np.r_[0.0, 0.0, -1.0], A_ub=np.c_[H, np.linalg.norm(H, axis=1)], b_ub=g,
                 bounds=[(None, None)] * 2 + [(0, None)], method="highs")
    c = lp.x[:2]
    root = np.linalg.cholesky(system.disturbance.cov)
    runs, hits, sat = 400_000, 0, 0.0
    x = np.tile(x0, (runs, 1))
    ok = np.ones(runs, bool)
    for k in range(N):
        v = tr.u_ref[k] + (x - tr.x_ref[k]) @ tr.gain[k].T
        u = _pull(H, g, c, v)
        sat += np.mean(np.any(u != v, axis=1))
        x = x @ A.T + u @ B.T + rng.standard_normal((runs, 2)) @ root.T
        ok &= np.all(np.abs(x) <= (1.0 if k < N - 1 else 0.3), axis=1)
    hits = int(ok.sum())
    p, se = hits / runs, np.sqrt(hits / runs * (1 - hits / runs) / runs)
    assert sat > 0.05 and 0.05 < p < 0.95   # the pull acts (this is not the linear loop); p is informative
    assert p - 0.01 <= res.lower_bound <= p + 4 * se, (res.lower_bound, p, se, res.bound_source)


def test_given_policy_is_checked() -> None:
    problem = double_integrator()
    N, n, m = problem.horizon, problem.n, problem.m
    with pytest.raises(InvalidProblem) as err:
        given_policy(problem, {"offsets": np.zeros((N, m)), "feedback": np.ones((N * m, N * n))})
    assert err.value.loc == "policy.feedback" and "j >= k" in err.value.msg
    with pytest.raises(InvalidProblem) as err:
        given_policy(problem, {"u_ref": np.zeros((N, m)), "x_ref": np.zeros((N, n)), "gain": np.zeros((N, n, m))})
    assert err.value.loc == "policy.gain"
    with pytest.raises(InvalidProblem) as err:
        solve(problem, X1, "ftbu", policy=Policy(np.zeros((N, m)), np.zeros((N * m, N * n))))
    assert err.value.loc == "policy"


# --------------------------------------------------------------------------- an exact 1-D closed loop

def _tracking(gentle: bool, u_max: float = exact.TRACK_UMAX) -> tuple[Problem, Tracking]:
    problem, u_ref, x_ref, gain = exact.tracking_case(gentle, u_max)
    return problem, Tracking(u_ref[:, None], x_ref[:, None], gain[:, None, None])


def test_exact_1d_tracking_truth() -> None:
    """The quadrature (worker/testing/exact.py: the state's density propagated on panels split where the
    input saturates) converges (nodes doubled) and agrees with plain simulation of the loop, from the point
    and from the belief (x0 drawn), saturating and linear (u_max = inf: a Gaussian event)."""
    for u_max, start in ((exact.TRACK_UMAX, exact.TRACK_X0), (exact.TRACK_UMAX, exact.TRACK_BELIEF),
                         (np.inf, exact.TRACK_BELIEF)):
        problem, tr = _tracking(False, u_max)
        truth = exact.tracking_truth(False, u_max, start)
        assert truth == pytest.approx(exact.tracking_truth(False, u_max, start, nodes=48), abs=1e-10)
        belief = isinstance(start, exact.GaussianStart)
        mean = start.mean if belief else np.array([start])
        p, se = tracking_mc(problem, mean, tr.u_ref, tr.x_ref, tr.gain, 400_000, 2,
                            cov=np.diag(start.std ** 2) if belief else None)
        assert truth == pytest.approx(p, abs=4 * se)
        assert 0.2 < truth < 0.9 if not belief else truth < exact.tracking_truth(False, u_max)   # the spread costs


def test_coverage_of_the_policy_certificate_on_an_exact_1d_case() -> None:
    """Over seeds at confidence 0.9, the bound exceeds the exact probability of the given loop no more
    often than the nominal 10% allows (P(Bin >= k) > 1e-3): the saturating gain (saturated Monte Carlo)
    and the gentle one (rarely saturating: the joint certificate runs too)."""
    for gentle in (False, True):
        c = exact.tracking_coverage(gentle, 0.9, 30)
        assert c.passed, (gentle, c.violations)
        assert c.estimates_above >= 3, gentle        # the margin, not a biased estimate, keeps them below
        assert "joint" in c.sources if gentle else c.sources == {"saturated_mc"}, c.sources


def test_coverage_of_the_belief_policy_certificate_on_an_exact_1d_case() -> None:
    """From x0 ~ N(0.6, 0.15^2), over 40 seeds at confidence 0.9: bounds above the exact probability (over x0 and
    the disturbance, x0 in K_0 included) within the binomial limit, for the saturating gain (saturated Monte
    Carlo, x0 drawn per trajectory) and the linear loop with no input bound (the joint event with x0's rows);
    nearly all within 0.01 of the truth."""
    for u_max, source in ((exact.TRACK_UMAX, "saturated_mc"), (np.inf, "joint")):
        c = exact.tracking_coverage(False, 0.9, 40, u_max, exact.TRACK_BELIEF)
        assert c.passed, (u_max, c.violations)
        assert c.estimates_above >= 4, u_max          # the margin, not a biased estimate, keeps them below
        assert c.close >= 0.9 * c.seeds and source in c.sources, (c.close, c.sources)


def test_tiny_belief_agrees_with_the_point() -> None:
    """A belief with covariance 1e-14 I answers as the point does, within the certificates' margins: the LQR
    tracking loop (saturated Monte Carlo) and, with no input bound, its joint event; its innovation form
    feeds x0 back exactly where the point's folds it into the offsets."""
    base = double_integrator()
    tr = lqr_tracking(base, X1, 10.0)
    free = Problem(base.system, base.horizon, Box([-np.inf], [np.inf]), base.tube, base.initial_set)
    tiny = Belief(np.asarray(X1, float), 1e-14 * np.eye(2))
    for problem, source in ((base, "saturated_mc"), (free, "joint")):
        point = solve(problem, X1, "affine", Options(seed=2), policy=tr).results[0]
        blur = solve(problem, tiny, "affine", Options(seed=2), policy=tr).results[0]
        assert point.bound_source == blur.bound_source == source
        assert blur.x0 == point.x0 and blur.x0_cov is not None and point.policy.get("x0_feedback") is None
        assert abs(blur.lower_bound - point.lower_bound) <= 0.01
        assert abs(blur.estimate - point.estimate) <= 4 * np.hypot(blur.std_error, point.std_error) + 1e-4
        X = np.array(blur.policy["x0_feedback"])
        folded = np.array(blur.policy["offsets"]) + (X @ np.asarray(X1, float)).reshape(-1, 1)
        assert np.allclose(folded, point.policy["offsets"], atol=1e-12)


def test_belief_tracking_bound_against_an_independent_monte_carlo() -> None:
    """An LQR tracking gain around FTBU's plan on the double integrator from x0 ~ N(X1, diag(0.1, 0.05)^2):
    the bound against 10^6 runs of the saturated state-feedback loop written here (x0 drawn with its own
    Cholesky factor, x0 in S counted), the service's own Monte Carlo check (x0 drawn) against the same; with
    no input bound the joint certificate (x0's rows and columns) against the same kind of simulation."""
    base = double_integrator()
    cov = np.diag([0.01, 0.0025])
    belief = Belief(np.asarray(X1, float), cov)
    tr = lqr_tracking(base, X1, 10.0)
    free = Problem(base.system, base.horizon, Box([-np.inf], [np.inf]), base.tube, base.initial_set)
    for problem, source in ((base, "saturated_mc"), (free, "joint")):
        solve(problem, belief, "affine", Options(), policy=tr)                  # compiled kernels loaded
        t0 = time.perf_counter()
        res = solve(problem, belief, "affine", Options(), policy=tr).results[0]
        elapsed = time.perf_counter() - t0
        p, se = tracking_mc(problem, np.asarray(X1, float), tr.u_ref, tr.x_ref, tr.gain, 1_000_000, 23, cov=cov)
        point = tracking_mc(problem, np.asarray(X1, float), tr.u_ref, tr.x_ref, tr.gain, 200_000, 24)[0]
        assert res.status == "checked" and res.bound_source == source
        assert p - 0.01 <= res.lower_bound <= p + 4 * se, (source, res.lower_bound, p, se)
        assert p < point - 0.01                       # the belief matters here: it is not the point's answer
        assert elapsed < 2.0, elapsed                 # about 0.2 s idle; generous for a shared machine
    checked = solve(base, belief, "affine", Options(seed=5, mc_samples=200_000), policy=tr).results[0]
    p, se = tracking_mc(base, np.asarray(X1, float), tr.u_ref, tr.x_ref, tr.gain, 400_000, 25, cov=cov)
    assert checked.mc_estimate == pytest.approx(p, abs=4 * np.hypot(se, checked.mc_std_error))


# --------------------------------------------------------------------------- the API, live


def test_api_certify_policy(tmp_path) -> None:
    from service.client import AsyncClient, Client, InvalidRequestError
    from service.testing.servers import LiveServer, di_request

    problem = double_integrator()
    tr = lqr_tracking(problem, X1, 10.0)
    body = di_request("affine", mc_samples=100_000)
    body["x0"] = X1.tolist()
    tracking = {"u_ref": tr.u_ref.tolist(), "x_ref": tr.x_ref.tolist(), "gain": tr.gain.tolist()}
    with LiveServer(tmp_path, workers=1) as server, Client(server.url, timeout=120) as client:
        res = client.certify_policy(body, tracking).results[0]
        p, se = tracking_mc(problem, X1, tr.u_ref, tr.x_ref, tr.gain, 400_000, 8)
        assert res.status == "checked" and p - 0.01 <= res.lower_bound <= p + 4 * se
        assert res.mc_estimate == pytest.approx(p, abs=4 * (se + res.mc_std_error))
        # an optimized policy, returned, sent back as is
        opt = client.underapprox({**body, "options": {}}).results[0]
        again = client.certify_policy(body, opt.policy).results[0]
        assert again.status == "checked" and abs(again.lower_bound - opt.lower_bound) < 0.01

        async def from_async() -> float:
            async with AsyncClient(server.url, timeout=120) as ac:
                return (await ac.certify_policy(body, opt.policy)).results[0].lower_bound
        import asyncio
        assert asyncio.run(from_async()) == pytest.approx(again.lower_bound, abs=0.01)
        bad = {**tracking, "gain": tr.gain[:, :, :1].tolist()}
        with pytest.raises(InvalidRequestError) as err:
            client.certify_policy(body, bad)
        assert err.value.detail[0]["field"] == "policy.gain[0]"
        with pytest.raises(InvalidRequestError) as err:
            client.certify_policy(body, {**tracking, "u_ref": tracking["u_ref"][:3]})
        assert err.value.detail[0]["field"] == "policy.u_ref"
        with pytest.raises(InvalidRequestError) as err:
            client.certify_policy(body, {**tracking, "x_ref": [["a", 0.0]] * 10})
        assert err.value.detail[0]["field"] == "policy.x_ref[0][0]"
        # a returned policy sent back as is over plain HTTP (its saturation fields included, and checked)
        import httpx
        raw = {**body, "options": {}, "policy": opt.policy.model_dump()}
        assert raw["policy"]["saturation"] == "clip"
        assert httpx.post(server.url + "/v1/underapprox", json=raw, timeout=120).status_code == 200
        raw["policy"]["saturation"] = "radial"
        r = httpx.post(server.url + "/v1/underapprox", json=raw, timeout=120)
        assert r.status_code == 422 and r.json()["detail"][0]["field"] == "policy.saturation"
        noncausal = {"offsets": opt.policy.offsets, "feedback": np.ones((10, 20)).tolist()}
        with pytest.raises(InvalidRequestError) as err:
            client.certify_policy(body, noncausal)
        assert err.value.detail[0]["field"] == "policy.feedback"
        with pytest.raises(InvalidRequestError) as err:
            client.underapprox({**body, "method": "ftbu", "policy": tracking})
        assert err.value.detail[0]["field"] == "policy"
