"""The Genz RQMC estimator against closed forms, quadrature and brute Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.stats import norm

from worker import Box, Gaussian, Polytope, Problem, System
from worker.engine.estimators.dense import Factor, estimate_dense, prioritized, shifted, weights, weights_grad
from worker.engine.estimators.gaussian import estimate, genz, point_set
from worker.engine.model.reference import X1, double_integrator
from worker.engine.support.precompute import precompute
from worker.testing.independent import brute_monte_carlo, tube_probability_1d

ORDERS = ["time", "prioritized"]


def _estimate(problem: Problem, x0, U, per: int = 1024, seed: int = 11, randomizations: int = 8,
              order: str = "time"):
    """The time-ordered recursion, or the prioritized one where it applies (else the time-ordered)."""
    pre = precompute(problem)
    x0, U = np.asarray(x0, float), np.asarray(U, float)
    factor = prioritized(pre, x0, U) if order == "prioritized" else None
    if factor is None:
        return estimate(pre, x0, U, point_set(pre.dim, per, randomizations, seed))
    return estimate_dense(factor, point_set(factor.dims, per, randomizations, seed))


@pytest.mark.parametrize("order", ORDERS)
def test_one_step_closed_form(order):
    system = System([[0.9]], [[0.5]], Gaussian([0.1], [[0.04]]))
    problem = Problem(system, 1, Box([-1], [1]), (Box([-0.2], [0.3]),))
    e = _estimate(problem, [0.2], [[-0.4]], order=order)
    mean = 0.9 * 0.2 - 0.2 + 0.1
    truth = norm.cdf(0.3, mean, 0.2) - norm.cdf(-0.2, mean, 0.2)
    assert e.std_error < 1e-12   # one step, one variable: the weight is the exact mass
    assert abs(e.value - truth) < 1e-12


@pytest.mark.slow
@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(a=st.floats(0.5, 1.2), b=st.floats(0.2, 1.0), x0=st.floats(-0.5, 0.5),
       std=st.floats(0.1, 0.5), seed=st.integers(0, 10_000), order=st.sampled_from(ORDERS))
def test_one_dimensional_tube_against_quadrature(a, b, x0, std, seed, order):
    rng = np.random.default_rng(seed)
    N = 4
    us = rng.uniform(-0.3, 0.3, N)
    sets = [(-1.0 - rng.uniform(0, 0.5), 1.0 + rng.uniform(0, 0.5)) for _ in range(N)]
    system = System([[a]], [[b]], Gaussian([0.0], [[std ** 2]]))
    problem = Problem(system, N, Box([-1], [1]), tuple(Box([lo], [hi]) for lo, hi in sets))
    e = _estimate(problem, [x0], us[:, None], order=order)
    truth = tube_probability_1d(a, b, x0, list(us), 0.0, std, sets)
    assert abs(e.value - truth) <= 4 * e.std_error + 2e-4


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
def test_independent_coordinates_factorize(order):
    """Diagonal dynamics, diagonal covariance, box sets: r is the product of 1-D probabilities."""
    a, b, std = np.array([0.95, 1.05, 0.8]), np.array([0.3, -0.2, 0.5]), np.array([0.2, 0.15, 0.3])
    N = 5
    x0 = np.array([0.1, -0.3, 0.4])
    rng = np.random.default_rng(3)
    U = rng.uniform(-1, 1, (N, 1))
    lo, hi = np.array([-1.0, -0.8, -1.2]), np.array([1.1, 0.9, 1.0])
    system = System(np.diag(a), b[:, None], Gaussian(np.zeros(3), np.diag(std ** 2)))
    problem = Problem(system, N, Box([-1], [1]), (Box(lo, hi),) * N)
    e = _estimate(problem, x0, U, order=order)
    truth = np.prod([tube_probability_1d(a[i], b[i], x0[i], list(U[:, 0]), 0.0, std[i], [(lo[i], hi[i])] * N)
                     for i in range(3)])
    assert abs(e.value - truth) <= 4 * e.std_error + 2e-4


def _random_problem(seed: int, ltv: bool, polytope: bool, f_shape: bool, singular: bool) -> tuple[Problem, np.ndarray,
                                                                                                   np.ndarray]:
    rng = np.random.default_rng(seed)
    n, m, N = 3, 2, 4
    p = 2 if f_shape else n
    def mat():
        return np.eye(n) + 0.15 * rng.standard_normal((n, n))
    A = [mat() for _ in range(N)] if ltv else mat()
    B = 0.3 * rng.standard_normal((n, m))
    F = rng.standard_normal((n, p)) * 0.7 if f_shape else None
    R = 0.25 * rng.standard_normal((p, p))
    cov = R @ R.T + 0.01 * np.eye(p)
    if singular:
        v = rng.standard_normal(p)
        cov = 0.06 * np.outer(v, v) / (v @ v) + 0.02 * np.outer(R[0], R[0])
    system = System(A, B, Gaussian(0.05 * rng.standard_normal(p), cov), F)
    tube = []
    for _ in range(N):
        if polytope:
            H = rng.standard_normal((5, n))
            H /= np.linalg.norm(H, axis=1, keepdims=True)
            tube.append(Polytope(H, rng.uniform(0.9, 1.6, 5)))
        else:
            tube.append(Box(-rng.uniform(0.9, 1.5, n), rng.uniform(0.9, 1.5, n)))
    problem = Problem(system, N, Box(-np.ones(m), np.ones(m)), tuple(tube))
    return problem, 0.2 * rng.standard_normal(n), rng.uniform(-0.5, 0.5, (N, m))


@pytest.mark.slow
@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), ltv=st.booleans(), polytope=st.booleans(), f_shape=st.booleans(),
       singular=st.booleans(), order=st.sampled_from(ORDERS))
def test_estimator_against_brute_monte_carlo(seed, ltv, polytope, f_shape, singular, order):
    problem, x0, U = _random_problem(seed, ltv, polytope, f_shape, singular)
    # 16 randomizations: the standard error over 8 is itself noisy (Student t with 7 dof has heavy
    # tails), and this comparison runs on many random systems
    e = _estimate(problem, x0, U, per=256, seed=seed, randomizations=16, order=order)
    p, se = brute_monte_carlo(problem, x0, U, 200_000, seed + 1)
    assert abs(e.value - p) <= 5 * np.hypot(e.std_error, se) + 1e-4


def test_noise_free_exact_zero_and_one():
    system = System(np.eye(2), np.eye(2), Gaussian(np.zeros(2), np.zeros((2, 2))))
    inside = Problem(system, 3, Box([-1, -1], [1, 1]), (Box([-2, -2], [2, 2]),) * 3)
    e = _estimate(inside, [0.5, 0.5], np.full((3, 2), 0.1))
    assert e.value == 1.0 and e.std_error == 0.0
    e = _estimate(inside, [0.5, 0.5], np.full((3, 2), 1.0))   # leaves the set at step 2
    assert e.value == 0.0 and e.std_error == 0.0


@pytest.mark.slow
def test_noise_in_one_direction_only():
    """F w moves only the second coordinate: the first is a deterministic check (a fixed row)."""
    system = System(np.eye(2), np.eye(2), Gaussian([0.0], [[0.09]]), F=[[0.0], [1.0]])
    problem = Problem(system, 2, Box([-1, -1], [1, 1]), (Box([-1, -1], [1, 1]),) * 2)
    e = _estimate(problem, [0.2, 0.0], np.zeros((2, 2)))
    truth = tube_probability_1d(1.0, 0.0, 0.0, [0.0, 0.0], 0.0, 0.3, [(-1, 1)] * 2)
    assert abs(e.value - truth) <= 4 * e.std_error + 2e-4
    e = _estimate(problem, [0.2, 0.0], np.array([[0.5, 0.0], [0.5, 0.0]]))  # x_2 first coordinate 1.2 > 1
    assert e.value == 0.0


def test_gradient_matches_finite_differences():
    problem, x0, U = _random_problem(5, True, True, True, False)
    pre = precompute(problem)
    pts = point_set(pre.dim, 64, 4, 9).points

    def logp(V):
        w, _ = genz(pre, x0, V, pts)
        return np.log(w.mean())

    w, dlogw = genz(pre, x0, U, pts, gradient=True)
    grad = (dlogw @ w) / w.sum()
    h = 1e-6
    fd = np.array([(logp(U + h * e.reshape(U.shape)) - logp(U - h * e.reshape(U.shape))) / (2 * h)
                   for e in np.eye(U.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("bad", [np.array([[1.0, 2.0], [2.0, 1.0]]), np.array([[1.0, 0.5], [0.0, 1.0]])])
def test_invalid_covariance_is_rejected(bad):
    with pytest.raises(ValueError, match="disturbance.cov"):
        Gaussian(np.zeros(2), bad)


def test_prioritized_turns_rows_beyond_the_noise_rank_into_exact_checks():
    """Boxes with full-rank noise: one variable per row; 5 rows per step on 3 noise dimensions: the rows
    beyond the rank become checks, and the estimate agrees with the time-ordered recursion's."""
    box, x0, U = _random_problem(1, True, False, False, False)
    f = prioritized(precompute(box), x0, U)
    assert f is not None and f.rank == f.rows
    poly, x0, U = _random_problem(1, True, True, False, False)
    f = prioritized(precompute(poly), x0, U)
    assert f is not None and f.rank == 3 * poly.horizon < f.rows
    t = _estimate(poly, x0, U, per=4096, order="time")
    p = _estimate(poly, x0, U, per=4096, order="prioritized")
    assert abs(p.value - t.value) <= 4 * np.hypot(p.std_error, t.std_error) + 1e-9


def test_prioritized_has_far_lower_variance_on_the_double_integrator():
    """The reason certification uses it (measured: ~50x lower standard error at 4096 points)."""
    problem = double_integrator()
    U = np.r_[-np.ones(9), 0.76][:, None]
    t = _estimate(problem, X1, U, per=512, order="time")
    p = _estimate(problem, X1, U, per=512, order="prioritized")
    assert p.std_error < t.std_error / 10
    assert abs(p.value - t.value) <= 4 * np.hypot(p.std_error, t.std_error)


def test_prioritized_gradient_matches_finite_differences_in_a_fixed_ordering():
    """The optimizer's surrogate: the ordering chosen at one plan, evaluated and differentiated at another."""
    problem = double_integrator()
    pre = precompute(problem)
    U0 = np.r_[-np.ones(9), 0.76][:, None]
    factor = prioritized(pre, X1, U0)
    pts = point_set(factor.rows, 16, 4, 3).points
    U1 = U0 + 0.05

    def logp(V):
        lo, hi, _ = shifted(pre, factor, V)
        return np.log(weights(Factor(factor.L, lo, hi, factor.perm, factor.scale, factor.rank, V.ravel()), pts).mean())

    w, dlogw = weights_grad(pre, factor, U1, pts)
    grad = (dlogw @ w) / w.sum()
    h = 1e-6
    fd = np.array([(logp(U1 + h * e.reshape(U1.shape)) - logp(U1 - h * e.reshape(U1.shape))) / (2 * h)
                   for e in np.eye(U1.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-7)
    assert abs(logp(U0) - np.log(weights(factor, pts).mean())) < 1e-12   # same bounds at the factor's own plan
