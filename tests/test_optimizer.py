"""The FTBU optimizer: its start when Boole's bound is 0, its stopping rule, feasibility of its plans.

Truths are computed here or in tests/exact.py: plain Monte Carlo simulated in this
module from the matrices the test writes down (not worker.engine.estimators.montecarlo), exact
Gauss-Legendre probabilities of decoupled systems, means and covariances propagated
here, closed forms, and linear programs posed here from those.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, minimize
from scipy.special import log_ndtr

from worker import Box, Gaussian, Options, Polytope, Problem, System, solve
from worker.engine.model.reference import chain
from worker.engine.optimizers.chance import max_margin_plan
from worker.engine.optimizers.inputs import frank_wolfe_gap, maximize
from worker.engine.support.precompute import cached_precompute
from worker.testing.exact import Decoupled, gaussian

# --------------------------------------------------------------------------- the 4-D chain where it stopped short

CHAIN_N = 12
CHAIN_TARGET = (np.array([-0.02, -0.55, -0.28, -0.17]), np.array([1.0, 0.23, 0.63, 0.44]))   # off-centre
# the better plan (found by a long, many-point optimization); P = 0.1328 by the Monte Carlo below,
# while the optimizer stopped after one step at its warm start, P = 0.1284 (seed 0)
BETTER = np.array([-0.081, -1, -1, 0.785, 1, 1, 1, 1, 1, -0.309, -1, -1])[:, None]


def _chain_problem() -> Problem:
    A, B = chain(4)
    system = System(A, B, Gaussian(np.zeros(4), 0.01 * np.eye(4)))
    return Problem.reach_avoid(system, CHAIN_N, Box([-1.0], [1.0]), Box(-np.ones(4), np.ones(4)), Box(*CHAIN_TARGET))


def _chain_monte_carlo(plans: list[np.ndarray], samples: int, seed: int) -> np.ndarray:
    """Success indicators (plans x samples) of x_{k+1} = A x_k + B u_k + w_k from x0 = 0, the same
    disturbances for every plan (common random numbers), A and B written out here."""
    A = np.array([[1, 0.1, 0.1**2 / 2, 0.1**3 / 6], [0, 1, 0.1, 0.1**2 / 2], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])
    B = np.array([0.1**4 / 24, 0.1**3 / 6, 0.1**2 / 2, 0.1])
    rng = np.random.default_rng(seed)
    x = [np.zeros((samples, 4)) for _ in plans]
    ok = np.ones((len(plans), samples), dtype=bool)
    for k in range(CHAIN_N):
        w = 0.1 * rng.standard_normal((samples, 4))
        lo, hi = ((-np.ones(4), np.ones(4)) if k < CHAIN_N - 1 else CHAIN_TARGET)
        for i, U in enumerate(plans):
            x[i] = x[i] @ A.T + U[k, 0] * B + w
            ok[i] &= np.all((x[i] >= lo) & (x[i] <= hi), axis=1)
    return ok


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_four_d_chain_reaches_the_better_plan(seed: int) -> None:
    """Boole's bound is 0 for every plan; the returned plan is at least as good as the better plan
    (common random numbers: the difference of the two plans' indicators has a far smaller spread;
    the plan of the optimizer that stopped short is 11 of those standard errors below)."""
    problem = _chain_problem()
    r = solve(problem, np.zeros(4), "ftbu", Options(seed=seed)).results[0]
    assert r.chance_bound == 0.0
    U = np.asarray(r.input_sequence)
    assert np.all(np.abs(U) <= 1.0)
    ok = _chain_monte_carlo([U, BETTER], 200_000, 2024)
    p, p_better = ok.mean(axis=1)
    se_diff = (ok[0].astype(float) - ok[1]).std() / np.sqrt(ok.shape[1])
    assert p >= p_better - 3 * se_diff, (p, p_better, se_diff)
    assert r.lower_bound <= p + 4 * np.sqrt(p * (1 - p) / ok.shape[1])


# --------------------------------------------------------------------------- the max-margin LP start

def _means_and_stds(problem: Problem, A: np.ndarray, B: np.ndarray, F: np.ndarray, cov: np.ndarray,
                    x0: np.ndarray, U: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """E[x_k] and the standard deviation of each coordinate, k = 1..N, propagated here."""
    m, S, out = np.asarray(x0, float), np.zeros((x0.size, x0.size)), []
    for k in range(problem.horizon):
        m = A @ m + B @ U[k]
        S = A @ S @ A.T + F @ cov @ F.T
        out.append((m.copy(), np.sqrt(np.diag(S))))
    return out


def _box_margins(problem: Problem, stats: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Normalized margins (hi - m) / s and (m - lo) / s of every box row of the tube."""
    rows = []
    for (mean, std), s in zip(stats, problem.tube, strict=True):
        rows += [(s.upper - mean) / std, (mean - s.lower) / std]
    return np.concatenate(rows)


def test_max_margin_plan_in_closed_form() -> None:
    """x_{k+1} = x_k + u_k + w_k, |u| <= 1, K_1 = [-1, 1], K_2 = [0.6, 1]: the best mean at step 2
    is the centre 0.8 (reachable from 0), margin 0.2 / (s sqrt 2), while step 1 allows 1 / s."""
    s = 0.1
    system = System([[1.0]], [[1.0]], Gaussian([0.0], [[s**2]]))
    problem = Problem(system, 2, Box([-1.0], [1.0]), (Box([-1.0], [1.0]), Box([0.6], [1.0])))
    pre, _ = cached_precompute(problem)
    U, t = max_margin_plan(problem, pre, np.zeros(1))
    assert t == pytest.approx(0.2 / (s * np.sqrt(2)), rel=1e-9)
    assert U.sum() == pytest.approx(0.8, abs=1e-9) and np.all(np.abs(U) <= 1.0)


def _random_system(seed: int, polytope_input: bool) -> tuple[Problem, np.ndarray, tuple[np.ndarray, ...]]:
    rng = np.random.default_rng(seed)
    n, m, N = 2, 2, 6
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.4 * np.eye(n) + 0.1 * rng.standard_normal((n, m))
    F = np.eye(n) + 0.2 * rng.standard_normal((n, n))
    cov = np.diag(rng.uniform(0.005, 0.05, n))
    inputs = (Polytope([[1, 1], [-1, 1], [1, -1], [-1, -1]], [1.0, 1.0, 1.0, 1.0]) if polytope_input
              else Box([-1, -0.5], [1, 0.5]))
    target = Box(rng.uniform(-0.6, 0.0, n), rng.uniform(0.0, 0.6, n))
    problem = Problem.reach_avoid(System(A, B, Gaussian(np.zeros(n), cov), F=F), N, inputs,
                                  Box([-1.5, -1.5], [1.5, 1.5]), target)
    return problem, rng.uniform(-1, 1, n), (A, B, F, cov)


def _input_feasible(problem: Problem, U: np.ndarray) -> bool:
    s = problem.input_set
    if isinstance(s, Box):
        return bool(np.all((U >= s.lower) & (U <= s.upper)))
    return bool(np.all(U @ s.H.T <= s.g))


@pytest.mark.parametrize("polytope_input", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_max_margin_plan_is_feasible_and_its_margin_is_the_lp_optimum(seed: int, polytope_input: bool) -> None:
    """The plan lies in U^N exactly; its smallest margin (means and stds propagated here) is the
    value returned, and equals the optimum of the LP posed here and solved by an interior point method."""
    problem, x0, (A, B, F, cov) = _random_system(seed, polytope_input)
    pre, _ = cached_precompute(problem)
    U, t = max_margin_plan(problem, pre, x0)
    assert _input_feasible(problem, U)
    assert _box_margins(problem, _means_and_stds(problem, A, B, F, cov, x0, U)).min() == pytest.approx(t, abs=1e-7)
    # the LP from this test's own propagation: margin rows are affine in U, columns by unit inputs
    N, m = problem.horizon, problem.m
    zero = _box_margins(problem, _means_and_stds(problem, A, B, F, cov, x0, np.zeros((N, m))))
    cols = []
    for j in range(N * m):
        e = np.zeros(N * m)
        e[j] = 1.0
        cols.append(_box_margins(problem, _means_and_stds(problem, A, B, F, cov, x0, e.reshape(N, m))) - zero)
    G = np.array(cols).T                                       # margins = zero + G U
    A_ub = np.hstack([-G, np.ones((G.shape[0], 1))])            # t <= zero + G U
    b_ub = zero
    s = problem.input_set
    if isinstance(s, Polytope):
        A_ub = np.vstack([A_ub, np.hstack([np.kron(np.eye(N), s.H), np.zeros((N * s.H.shape[0], 1))])])
        b_ub = np.concatenate([b_ub, np.tile(s.g, N)])
        bounds = [(None, None)] * (N * m)
    else:
        bounds = list(zip(np.tile(s.lower, N), np.tile(s.upper, N), strict=True))
    ref = linprog(np.r_[np.zeros(N * m), -1.0], A_ub=A_ub, b_ub=b_ub, bounds=bounds + [(None, None)],
                  method="highs-ipm")
    assert ref.status == 0
    assert t == pytest.approx(-ref.fun, abs=1e-6)


# --------------------------------------------------------------------------- the stopping rule

def _log_phi_objective(rng: np.random.Generator, dim: int) -> tuple:
    """f(U) = sum_i log Phi(c_i + a_i . U): smooth and concave, rows scaled over three decades
    (ill-conditioned, the case where a per-iteration ftol stops early)."""
    a = rng.standard_normal((3 * dim, dim)) * 10.0 ** rng.uniform(-3, 0, (3 * dim, 1))
    c = rng.uniform(-2, 1, 3 * dim)

    def f(U: np.ndarray) -> tuple[float, np.ndarray]:
        z = c + a @ U.ravel()
        lp = log_ndtr(z)
        ratio = np.exp(-0.5 * z * z - lp) / np.sqrt(2 * np.pi)
        return float(lp.sum()), a.T @ ratio

    return f


def _input_problem(N: int, polytope: bool) -> Problem:
    system = System(np.eye(2), np.eye(2), Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    inputs = (Polytope([[1, 1], [-1, 1], [1, -1], [-1, -1], [1, 0]], [1.0, 1.0, 1.0, 1.0, 0.3]) if polytope
              else Box([-1.0, -0.5], [1.0, 0.5]))
    return Problem.reach_avoid(system, N, inputs, Box([-5, -5], [5, 5]), Box([-4, -4], [4, 4]))


@pytest.mark.slow
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), polytope=st.booleans(), N=st.integers(1, 6))
def test_maximize_is_never_worse_than_its_start_and_stops_within_the_rule(seed: int, polytope: bool, N: int) -> None:
    """From any feasible start: never below the start's value, the plan exactly feasible, and when it
    reports convergence the true optimum (a long solve from there) is within the allowed gain."""
    rng = np.random.default_rng(seed)
    problem = _input_problem(N, polytope)
    f = _log_phi_objective(rng, 2 * N)
    U0 = rng.uniform(-0.5, 0.5, (N, 2)) * [1.0, 0.5]
    if polytope:
        U0 = np.clip(U0, -0.25, 0.25)                         # inside the diamond and below u_1 <= 0.3
    assert _input_feasible(problem, U0)
    allowed = 1e-6
    out = maximize(problem, f, U0, 2000, np.inf, negligible=lambda value, gain: gain <= allowed)
    assert _input_feasible(problem, out.U)
    assert out.value >= f(U0)[0]
    assert out.value == f(out.U)[0]
    if out.converged:
        x = out.U.ravel()
        if polytope:
            s = problem.input_set
            cons = {"type": "ineq", "fun": lambda v: np.tile(s.g, N) - np.kron(np.eye(N), s.H) @ v}
            best = minimize(lambda v: tuple(-q for q in f(v)), x, jac=True, method="SLSQP", constraints=[cons],
                            options={"ftol": 1e-15, "maxiter": 5000})
        else:
            best = minimize(lambda v: tuple(-q for q in f(v)), x, jac=True, method="L-BFGS-B",
                            bounds=[(-1, 1), (-0.5, 0.5)] * N, options={"ftol": 1e-15, "gtol": 1e-12,
                                                                          "maxiter": 5000})
        assert -best.fun - out.value <= allowed + 1e-9


def test_frank_wolfe_gap_of_a_box_against_its_vertices() -> None:
    """The gap max_V g.(V - U) over a box is attained at a vertex: compare with all vertices."""
    rng = np.random.default_rng(3)
    problem = _input_problem(2, False)
    U = rng.uniform(-0.4, 0.4, (2, 2))
    g = rng.standard_normal(4)
    vertices = np.array(np.meshgrid(*[(lo, hi) for lo, hi in [(-1, 1), (-0.5, 0.5)] * 2], indexing="ij"))
    best = max(float(g @ (v - U.ravel())) for v in vertices.reshape(4, -1).T)
    assert frank_wolfe_gap(problem, U, g) == pytest.approx(best, rel=1e-12)


# --------------------------------------------------------------------------- FTBU against exact truths

@pytest.mark.slow
@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), width=st.floats(0.15, 0.5))
def test_optimized_plan_is_never_worse_than_its_starts(seed: int, width: float) -> None:
    """Decoupled 2-D systems (exact truth): the FTBU plan is at least as good as Boole's plan (the
    warm start) and, when Boole's bound is 0, the max-margin plan, up to the tolerance."""
    rng = np.random.default_rng(seed)
    case = Decoupled(rng.uniform(0.8, 1.0, 2), rng.uniform(0.3, 0.6, 2),
                     tuple(gaussian(0.0, s) for s in rng.uniform(0.1, 0.25, 2)), np.tile([-1.0, 1.0], (2, 1)),
                     np.array([[-width, width], [-width, width]]) + rng.uniform(-0.3, 0.3, (2, 1)), 6)
    problem = case.problem()
    x0 = rng.uniform(-0.5, 0.5, 2)
    options = Options(seed=seed)
    r = solve(problem, x0, "ftbu", options).results[0]
    U = np.asarray(r.input_sequence)
    assert np.all(np.abs(U) <= 1.0)
    c = solve(problem, x0, "chance").results[0]
    truth = case.truth(x0, U)
    assert truth >= case.truth(x0, np.asarray(c.input_sequence)) - options.tolerance
    if c.lower_bound == 0.0:
        lp = max_margin_plan(problem, cached_precompute(problem)[0], x0)
        assert lp is not None and truth >= case.truth(x0, lp[0]) - options.tolerance
