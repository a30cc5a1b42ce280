"""Method ``affine`` against independent truths: Monte Carlo of the saturated loop written here,
the DP value, the open-loop bound, and exact quadrature of a 1-D closed loop."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog

from worker import Box, Gaussian, Laplace, Options, Polytope, Problem, System, solve
from worker.engine.model.belief import Belief
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.reference import CWH_X0, X1, X2, cwh, double_integrator
from worker.engine.solvers.affine import Policy, joint_bound
from worker.engine.support.precompute import cached_precompute
from worker.testing.exact import LOOP_BELIEF, LOOP_X0, allowed, closed_loop_1d, closed_loop_problem
from worker.testing.exact import affine_coverage as exact_affine_coverage

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

FAST = {"time_limit_s": 60.0, "tolerance": 0.01}   # generous: these tests check bounds, not speed


def _policy(res) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(res.policy["offsets"], float), np.asarray(res.policy["feedback"], float)


def _chebyshev(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    m = H.shape[1]
    res = linprog(np.r_[np.zeros(m), -1.0], A_ub=np.hstack([H, np.linalg.norm(H, axis=1)[:, None]]), b_ub=g,
                  bounds=[(None, None)] * m + [(0, None)], method="highs")
    return res.x[:m]


def _saturate(input_set, v: np.ndarray) -> np.ndarray:
    """Clipping, or the radial pull toward the Chebyshev centre (the documented map), computed here."""
    if isinstance(input_set, Box):
        return np.clip(v, input_set.lower, input_set.upper)
    c = _chebyshev(input_set.H, input_set.g)
    t = np.max(((v - c) @ input_set.H.T) / (input_set.g - input_set.H @ c), axis=1, keepdims=True)
    return np.where(t > 1.0, c + (v - c) / np.maximum(t, 1.0), v)


def _inside(s, x: np.ndarray) -> np.ndarray:
    if isinstance(s, Box):
        return np.all((x >= s.lower) & (x <= s.upper), axis=1)
    return np.all(x @ s.H.T <= s.g + 1e-12, axis=1)


def _closed_loop_mc(problem: Problem, x0: np.ndarray, offsets: np.ndarray, K: np.ndarray, runs: int,
                    seed: int, cov: np.ndarray | None = None, X: np.ndarray | None = None) -> tuple[float, float]:
    """Plain simulation of u_k = sat(d_k + X_k x_0 + sum_j K_kj e_j), e_j = x_{j+1} - A x_j - B u_j; with ``cov``
    from x_0 ~ N(x0, cov) (its own Cholesky factor), which must lie in the initial set."""
    rng = np.random.default_rng(seed)
    d = problem.system.disturbance
    vals, vecs = np.linalg.eigh(d.cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    N, n, m = problem.horizon, problem.n, problem.m
    x = np.tile(x0, (runs, 1))
    ok = np.ones(runs, bool)
    if cov is not None:
        x = x + rng.standard_normal((runs, n)) @ np.linalg.cholesky(cov).T
        ok = _inside(problem.initial_set, x)
    start = x.copy()
    innovations = np.zeros((runs, N * n))
    for k in range(N):
        v = offsets[k] + innovations @ K[k * m:(k + 1) * m].T
        if X is not None:
            v = v + start @ X[k * m:(k + 1) * m].T
        u = _saturate(problem.input_set, v)
        assert np.all(_inside(problem.input_set, u))
        w = d.mean + rng.standard_normal((runs, d.dim)) @ root.T
        x_next = x @ problem.As[k].T + u @ problem.Bs[k].T + w @ problem.Fs[k].T
        innovations[:, k * n:(k + 1) * n] = x_next - x @ problem.As[k].T - u @ problem.Bs[k].T
        x = x_next
        ok &= _inside(problem.tube[k], x)
    p = ok.mean()
    return float(p), float(np.sqrt(max(p * (1 - p), 1e-12) / runs))


def _random_problem(seed: int, polytopes: bool, ltv: bool) -> tuple[Problem, np.ndarray]:
    rng = np.random.default_rng(seed)
    n, m, p, N = 2, 2, 3, 4
    A = [np.eye(n) + 0.1 * rng.standard_normal((n, n)) for _ in range(N if ltv else 1)]
    B = [0.3 * np.eye(n) + 0.05 * rng.standard_normal((n, m)) for _ in range(N if ltv else 1)]
    F = 0.2 * rng.standard_normal((n, p))
    M = rng.standard_normal((p, p))
    cov = 0.2 * (M @ M.T + 0.2 * np.eye(p))
    system = System(np.array(A) if ltv else A[0], np.array(B) if ltv else B[0], Gaussian(np.zeros(p), cov),
                    F=F)
    if polytopes:
        ang = np.linspace(0, 2 * np.pi, 6, endpoint=False) + rng.uniform(0, 1)
        H = np.c_[np.cos(ang), np.sin(ang)]
        input_set = Polytope(H, 0.4 * np.ones(6))            # a hexagon: a unique Chebyshev centre
        safe = Polytope(np.r_[H, [[1.0, 1.0]]], np.r_[1.5 * np.ones(6), 1.2])
        target = Polytope(H, 0.6 * np.ones(6))
    else:
        input_set = Box(-0.4 * np.ones(m), 0.4 * np.ones(m))
        safe, target = Box(-1.5 * np.ones(n), 1.5 * np.ones(n)), Box(-0.6 * np.ones(n), 0.6 * np.ones(n))
    problem = Problem.reach_avoid(system, N, input_set, safe, target)
    return problem, rng.uniform(-0.8, 0.8, n)


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), polytopes=st.booleans(), ltv=st.booleans())
def test_saturated_monte_carlo_covers_the_bound(seed: int, polytopes: bool, ltv: bool) -> None:
    problem, x0 = _random_problem(seed, polytopes, ltv)
    res = solve(problem, x0, "affine", Options(**FAST)).results[0]
    offsets, K = _policy(res)
    N, n, m = problem.horizon, problem.n, problem.m
    assert offsets.shape == (N, m) and K.shape == (N * m, N * n)
    for k in range(N):
        assert not K[k * m:(k + 1) * m, k * n:].any()           # block strictly lower triangular
    p, se = _closed_loop_mc(problem, x0, offsets, K, 40_000, seed + 1)
    assert res.bound_source in ("joint", "saturated_mc")
    assert res.lower_bound <= p + 4 * se, (res.lower_bound, p, res.bound_source)
    open_loop = solve(problem, x0, "ftbu", Options(**FAST)).results[0].lower_bound
    assert res.lower_bound >= open_loop - FAST["tolerance"], (res.lower_bound, open_loop)


def test_cwh_feedback_beats_open_loop_by_far() -> None:
    problem = cwh()
    opts = Options(time_limit_s=10.0)
    res = solve(problem, CWH_X0, "affine", opts).results[0]
    ftbu = solve(problem, CWH_X0, "ftbu", opts).results[0]
    p, se = _closed_loop_mc(problem, CWH_X0, *_policy(res), 40_000, 3)
    assert res.lower_bound >= 0.99 > ftbu.lower_bound + 0.1
    assert res.lower_bound <= p + 4 * se


@pytest.fixture(scope="module")
def di_dp() -> dict[tuple[float, float], float]:
    starts = [tuple(X1), tuple(X2), (0.5, 0.0), (-0.8, 0.3)]
    out = solve(double_integrator(), np.array(starts), "dp", Options(grid_spacing=0.0125, input_spacing=0.1))
    return {s: r.value for s, r in zip(starts, out.results, strict=True)}


def test_double_integrator_between_open_loop_and_dp(di_dp: dict[tuple[float, float], float]) -> None:
    """FTBU <= affine <= DP (+ the DP's discretization error, under 2e-3 at this spacing: test_dp)."""
    problem = double_integrator()
    opts = Options(time_limit_s=10.0, tolerance=0.003)
    starts = np.array(list(di_dp))
    aff = solve(problem, starts, "affine", opts).results
    ol = solve(problem, starts, "ftbu", opts).results
    for s, a, o in zip(di_dp, aff, ol, strict=True):
        assert o.lower_bound <= a.lower_bound <= di_dp[s] + 3e-3, (s, o.lower_bound, a.lower_bound, di_dp[s])
    assert min(aff[0].lower_bound, aff[1].lower_bound) > 0.434 + 0.02   # strictly above open loop's W*


def test_never_below_open_loop_when_feedback_cannot_help() -> None:
    """A one-step horizon: the only input is u_0 = d_0, so the answer is the FTBU plan itself."""
    system = System([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]], Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    problem = Problem.reach_avoid(system, 1, Box([-1.0], [1.0]), Box([-1.0, -1.0], [1.0, 1.0]),
                                  Box([-0.3, -0.3], [0.3, 0.3]))
    opts = Options(**FAST)
    a = solve(problem, [0.1, 0.2], "affine", opts).results[0]
    o = solve(problem, [0.1, 0.2], "ftbu", opts).results[0]
    assert a.lower_bound == o.lower_bound
    assert np.allclose(_policy(a)[0], o.input_sequence) and not _policy(a)[1].any()


# --------------------------------------------------------------------------- exact 1-D closed loop

X0_1D = LOOP_X0


def test_exact_1d_quadrature_matches_simulation() -> None:
    """The quadrature itself, against this file's Monte Carlo (guards the truth used below)."""
    offsets, K = np.array([[-0.2], [0.1], [0.0]]), np.zeros((3, 3))
    K[1, 0], K[2, 0], K[2, 1] = -0.7, -0.5, -0.9
    p, se = _closed_loop_mc(closed_loop_problem(), np.array([X0_1D]), offsets, K, 200_000, 11)
    assert closed_loop_1d(offsets, K, False) == pytest.approx(p, abs=4 * se)


def test_exact_1d_quadrature_from_a_belief_matches_simulation() -> None:
    """The belief version of the quadrature (x0 ~ N(0.3, 0.2^2) integrated too, its feedback X in the loop)
    converges and agrees with this file's Monte Carlo, x0 drawn."""
    offsets, K = np.array([[-0.2], [0.1], [0.0]]), np.zeros((3, 3))
    K[1, 0], K[2, 0], K[2, 1] = -0.7, -0.5, -0.9
    X = np.array([[-0.6], [-0.3], [-0.2]])
    exact = closed_loop_1d(offsets, K, x0=LOOP_BELIEF, x0_feedback=X)
    assert exact == pytest.approx(closed_loop_1d(offsets, K, x0=LOOP_BELIEF, x0_feedback=X, nodes=240, x0_nodes=32),
                                  abs=1e-5)
    p, se = _closed_loop_mc(closed_loop_problem(), LOOP_BELIEF.mean, offsets, K, 400_000, 12,
                            cov=np.diag(LOOP_BELIEF.std ** 2), X=X)
    assert exact == pytest.approx(p, abs=4 * se)
    assert abs(exact - closed_loop_1d(offsets, K, x0=LOOP_BELIEF)) > 0.01     # X matters


def test_coverage_of_the_optimized_policy_from_a_belief() -> None:
    """From x0 ~ N(0.3, 0.2^2), 30 seeds at confidence 0.9: the optimized policy's bound (its x0 feedback
    included) above the exact probability of that policy within the binomial limit, nearly all within 0.01,
    and above the open-loop bound from the same belief."""
    c = exact_affine_coverage(0.5, 0.9, 30, LOOP_BELIEF, tolerance=0.004)
    assert c.passed and c.close >= 0.9 * c.seeds, (c.violations, c.close)
    belief = Belief(LOOP_BELIEF.mean, np.diag(LOOP_BELIEF.std ** 2))
    res = solve(closed_loop_problem(), belief, "affine", Options(confidence=0.9, tolerance=0.01)).results[0]
    ftbu = solve(closed_loop_problem(), belief, "ftbu", Options(confidence=0.9, tolerance=0.01)).results[0]
    assert res.lower_bound > ftbu.lower_bound + 0.02 and np.any(res.policy["x0_feedback"])


def test_optimized_from_a_belief_against_monte_carlo() -> None:
    """The double integrator from x0 ~ N(X1, diag(0.1, 0.05)^2) and from a wide N(0, 0.2^2 I): the bound below a
    Monte Carlo of the returned policy written here (x0 drawn, its feedback on x0 applied) and within 0.01 of
    it, above the open-loop bound from the belief; from the wide belief the feedback on x0 is worth much (the
    same policy with X x0 replaced by X mean, on the same draws, does far worse)."""
    problem = double_integrator()
    for mean, cov in ((np.asarray(X1, float), np.diag([0.01, 0.0025])), (np.zeros(2), 0.04 * np.eye(2))):
        belief = Belief(mean, cov)
        res = solve(problem, belief, "affine", Options(time_limit_s=60.0)).results[0]
        offsets, K = _policy(res)
        X = np.asarray(res.policy["x0_feedback"], float)
        p, se = _closed_loop_mc(problem, mean, offsets, K, 400_000, 31, cov=cov, X=X)
        assert p - 0.01 <= res.lower_bound <= p + 4 * se, (res.lower_bound, p)
        ftbu = solve(problem, belief, "ftbu", Options(time_limit_s=60.0)).results[0]
        assert res.lower_bound >= ftbu.lower_bound + 0.02, (res.lower_bound, ftbu.lower_bound)
    folded = offsets + (X @ mean).reshape(offsets.shape)                  # X at the mean, not on x0
    blind, _ = _closed_loop_mc(problem, mean, folded, K, 400_000, 31, cov=cov)
    assert blind < p - 0.05, (blind, p)          # measured: 0.75 against 0.90


def test_coverage_of_the_certificates_on_an_exact_1d_case() -> None:
    """Over seeds, the certified bounds at confidence 0.9 exceed the exact value of their own policy
    at most about 10% of the time (with no margin they would about half the time); feedback helps.
    (worker/testing/exact.py propagates open-loop plans; the closed-loop quadrature is
    :func:`worker.testing.exact.closed_loop_1d`.)"""
    problem = closed_loop_problem()
    x0 = np.array([X0_1D])
    seeds = range(24)
    confidence = 0.9
    exceed_sat = exceed_joint = estimate_above = 0
    pre, _ = cached_precompute(problem)
    gains = []
    for seed in seeds:
        opts = Options(confidence=confidence, seed=seed, tolerance=0.004, time_limit_s=5.0)
        res = solve(problem, x0, "affine", opts).results[0]
        offsets, K = _policy(res)
        truth = closed_loop_1d(offsets, K, False)
        exceed_sat += res.lower_bound > truth
        estimate_above += res.estimate > truth
        gains.append(res.lower_bound)
        # the joint certificate of a gentle policy that keeps the inputs inside U most of the time
        gentle = Policy(np.clip(offsets, -0.3, 0.3), 0.5 * K)
        jb = joint_bound(pre, problem, x0, gentle, opts, time.perf_counter() + 5.0)
        assert jb is not None
        exceed_joint += jb[0] > closed_loop_1d(gentle.offsets, gentle.feedback, True)
    open_loop = solve(problem, x0, "ftbu", Options(confidence=confidence)).results[0].lower_bound
    assert min(gains) > open_loop + 0.02
    limit = allowed(len(seeds), confidence)      # what the nominal 10% rate allows (P(Bin >= k) > 1e-3)
    assert exceed_sat <= limit and exceed_joint <= limit, (exceed_sat, exceed_joint, limit)
    assert estimate_above >= 5          # the margin, not a biased estimate, keeps the bounds below


def test_rejects_non_gaussian_and_input_sequences() -> None:
    system = System([[1.0]], [[1.0]], Laplace([0.0], [0.1]))
    problem = Problem.reach_avoid(system, 2, Box([-1.0], [1.0]), Box([-1.0], [1.0]), Box([-0.5], [0.5]))
    with pytest.raises(InvalidProblem, match="Gaussian"):
        solve(problem, [0.0], "affine")
    with pytest.raises(InvalidProblem, match="input_sequence"):
        solve(closed_loop_problem(), [0.0], "affine", input_sequence=np.zeros((3, 1)))


# --------------------------------------------------------------------------- the API, live


def _cwh_body(**options: object) -> dict:
    problem = cwh()
    safe, target = problem.tube[0], problem.tube[-1]
    return {
        "system": {"A": problem.As[0].tolist(), "B": problem.Bs[0].tolist(),
                   "disturbance": {"type": "gaussian", "mean": [0.0] * 4,
                                   "cov": problem.system.disturbance.cov.tolist()}},
        "horizon": problem.horizon,
        "input_set": {"lower": [-0.1, -0.1], "upper": [0.1, 0.1]},
        "safe_set": {"H": safe.H.tolist(), "g": safe.g.tolist()},
        "target_set": {"lower": target.lower.tolist(), "upper": target.upper.tolist()},
        "x0": CWH_X0.tolist(), "method": "affine", "options": options,
    }


def test_api_end_to_end(tmp_path) -> None:
    from service.client import Client, InvalidRequestError, PolicyRunner
    from service.testing.servers import LiveServer, di_request

    with LiveServer(tmp_path, workers=1) as server, Client(server.url, timeout=120) as client:
        body = _cwh_body(mc_samples=20_000, time_limit_s=20.0)
        res = client.underapprox(body).results[0]
        assert res.bound_source == "saturated_mc" and res.lower_bound >= 0.99
        assert res.mc_estimate >= res.lower_bound - 4 * res.mc_std_error
        # the client's step-by-step runner is the policy the bound is for: same inputs on the same draws
        problem = cwh()
        offsets, K = np.array(res.policy.offsets), np.array(res.policy.feedback)
        assert offsets.shape == (5, 2) and K.shape == (10, 20)
        rng = np.random.default_rng(5)
        root = np.sqrt(np.diag(problem.system.disturbance.cov))
        kept = 0
        for _ in range(300):
            runner = PolicyRunner.from_request(res.policy, body)
            x, ok, e = CWH_X0.copy(), True, np.zeros(20)
            for k in range(5):
                u = np.array(runner.input(x))
                v = offsets[k] + K[2 * k:2 * k + 2] @ e
                assert np.allclose(u, np.clip(v, -0.1, 0.1), atol=1e-15)
                w = root * rng.standard_normal(4)
                x_next = problem.As[k] @ x + problem.Bs[k] @ u + w
                e[4 * k:4 * k + 4] = w
                x = x_next
                ok &= bool(np.all(problem.tube[k].contains(x[None])))
            kept += ok
        assert kept >= 290
        job = client.submit_job(di_request("affine", time_limit_s=10.0))
        done = client.wait_job(job.id, timeout=120)
        assert done.status == "succeeded" and done.result.method == "affine"
        assert done.result.results[0].lower_bound > 0.434 + 0.02
        laplace = _cwh_body()
        laplace["system"]["disturbance"] = {"type": "laplace", "mean": [0.0] * 4, "scale": [0.01] * 4}
        with pytest.raises(InvalidRequestError) as err:
            client.underapprox(laplace)
        assert err.value.detail[0]["field"] == "method" and "Gaussian" in err.value.detail[0]["msg"]
        given = _cwh_body()
        given["input_sequence"] = [[0.0, 0.0]] * 5
        with pytest.raises(InvalidRequestError) as err:
            client.underapprox(given)
        assert err.value.detail[0]["field"] == "input_sequence"


def test_api_from_a_belief(tmp_path) -> None:
    """Over HTTP (a real server): method affine with a belief x0 answers 200 with a bound below its Monte Carlo
    check (x0 drawn) and above the open-loop bound from the belief; the returned policy (its x0 feedback
    included) is what PolicyRunner flies and certifies again when sent back; a bad covariance is a 422."""
    import httpx

    from service.client import Client, InvalidRequestError, PolicyRunner
    from service.testing.servers import LiveServer, di_request

    belief = {"mean": [0.0, 0.0], "cov": [[0.04, 0.0], [0.0, 0.04]]}
    body = {**di_request("affine", mc_samples=100_000), "x0": belief}
    with LiveServer(tmp_path, workers=1) as server, Client(server.url, timeout=120) as client:
        raw = httpx.post(server.url + "/v1/underapprox", json=body, timeout=120)
        assert raw.status_code == 200, raw.text
        res = client.underapprox(body).results[0]
        assert res.x0 == belief["mean"] and res.x0_cov == belief["cov"] and res.status == "optimal"
        assert res.lower_bound <= res.mc_estimate + 4 * res.mc_std_error
        ftbu = client.underapprox({**body, "method": "ftbu", "options": {}}).results[0]
        assert res.lower_bound >= ftbu.lower_bound + 0.1, (res.lower_bound, ftbu.lower_bound)   # 0.90 vs 0.62
        offsets, K = np.array(res.policy.offsets), np.array(res.policy.feedback)
        X = np.array(res.policy.x0_feedback)
        assert X.shape == (10, 2) and np.any(X)
        # the client's runner applies u_k = clip(d_k + X_k x_0 + sum_j K_kj e_j) on the observed states
        problem = double_integrator()
        rng = np.random.default_rng(6)
        for _ in range(50):
            runner = PolicyRunner.from_request(res.policy, body)
            x0 = rng.multivariate_normal(belief["mean"], belief["cov"])
            x, e = x0.copy(), np.zeros(20)
            for k in range(10):
                u = np.array(runner.input(x))
                assert np.allclose(u, np.clip(offsets[k] + X[k] @ x0 + K[k] @ e, -1.0, 1.0), atol=1e-15)
                w = rng.normal(0.0, 0.1, 2)
                x = problem.As[k] @ x + problem.Bs[k] @ u + w
                e[2 * k:2 * k + 2] = w
        again = client.certify_policy({**body, "options": {"seed": 4}}, res.policy).results[0]
        assert again.status == "checked" and abs(again.lower_bound - res.lower_bound) < 0.01
        bad = {**body, "x0": {"mean": [0.0, 0.0], "cov": [[0.04, 0.0], [0.0, -0.04]]}}
        with pytest.raises(InvalidRequestError) as err:
            client.underapprox(bad)
        assert err.value.detail[0]["field"] == "x0.cov"


def test_time_limit_returns_a_certified_policy() -> None:
    """A budget far too short for the search: still a policy, a bound below its Monte Carlo, time_limit."""
    from worker.engine.model.reference import chain_problem
    problem = chain_problem(10, 1.5, 0.6)
    x0 = np.zeros(10)
    res = solve(problem, x0, "affine", Options(time_limit_s=0.3)).results[0]
    assert res.status == "time_limit" and res.policy is not None
    p, se = _closed_loop_mc(problem, x0, *_policy(res), 40_000, 9)
    assert 0.0 < res.lower_bound <= p + 4 * se
