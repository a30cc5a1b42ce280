"""FTBU and the chance bound through the front door: honest, feasible, anytime."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import stats

from worker import Box, Gaussian, Options, Polytope, Problem, System, solve
from worker.engine.model.reference import X1, X2, double_integrator
from worker.engine.support import stop
from worker.testing import exact
from worker.testing.independent import brute_monte_carlo


@pytest.mark.slow
def test_double_integrator_reference_points():
    """reference values (docs/method.md): W* is about 0.434 at x1 and x2; the bound must be honest and near it."""
    problem = double_integrator()
    res = solve(problem, np.vstack([X1, X2]), "ftbu", Options(seed=3))
    for r in res.results:
        U = np.asarray(r.input_sequence)
        p, se = brute_monte_carlo(problem, np.asarray(r.x0), U, 400_000, 17)
        assert r.lower_bound <= p + 4 * se
        assert r.lower_bound >= 0.425
        assert p <= 0.479 + 4 * se      # never above the converged closed-loop DP value
        assert r.chance_bound <= r.lower_bound
        assert np.all(np.abs(U) <= 1.0)
        assert r.status == "optimal"


def test_cache_hit_on_repeat_and_batch_consistency():
    problem = double_integrator()
    first = solve(problem, X1, "chance")
    second = solve(double_integrator(), X1, "chance")   # same content, new objects
    assert second.cache_hit and second.cache_key == first.cache_key
    assert second.results[0].lower_bound == first.results[0].lower_bound


def _random_case(seed: int, polytope_input: bool):
    rng = np.random.default_rng(seed)
    n, m, N = 2, 2, 5
    A = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = 0.4 * np.eye(n) + 0.1 * rng.standard_normal((n, m))
    R = 0.2 * rng.standard_normal((n, n))
    system = System(A, B, Gaussian(np.zeros(n), R @ R.T + 0.01 * np.eye(n)))
    if polytope_input:
        inputs = Polytope([[1, 1], [-1, 1], [1, -1], [-1, -1]], [1.0, 1.0, 1.0, 1.0])   # a diamond
    else:
        inputs = Box([-1, -0.5], [1, 0.5])
    safe = Box([-1.5, -1.5], [1.5, 1.5])
    target = Box(rng.uniform(-0.6, -0.2, n), rng.uniform(0.2, 0.6, n))
    return Problem.reach_avoid(system, N, inputs, safe, target), rng.uniform(-1, 1, n)


@pytest.mark.slow
@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), polytope_input=st.booleans())
def test_certified_bound_is_below_monte_carlo_truth(seed, polytope_input):
    problem, x0 = _random_case(seed, polytope_input)
    r = solve(problem, x0, "ftbu", Options(seed=seed)).results[0]
    U = np.asarray(r.input_sequence)
    assert problem.input_feasible(U)             # exactly, no tolerance
    p, se = brute_monte_carlo(problem, x0, U, 200_000, seed + 5)
    assert r.lower_bound <= p + 4 * se + 1e-9
    assert r.chance_bound <= r.lower_bound + 1e-12
    c = solve(problem, x0, "chance").results[0]
    pc, sec = brute_monte_carlo(problem, x0, np.asarray(c.input_sequence), 200_000, seed + 6)
    assert c.lower_bound <= pc + 4 * sec + 1e-9
    assert problem.input_feasible(np.asarray(c.input_sequence))


def test_x0_outside_safe_set_is_zero_with_status():
    r = solve(double_integrator(), [1.5, 0.0], "ftbu").results[0]
    assert r.status == "infeasible" and r.lower_bound == 0.0 and "outside" in r.message


@pytest.mark.slow
def test_given_plan_is_certified_not_optimized():
    problem = double_integrator()
    U = np.zeros((10, 1))
    r = solve(problem, X1, "ftbu", Options(seed=1), input_sequence=U).results[0]
    assert r.status == "checked"
    np.testing.assert_array_equal(np.asarray(r.input_sequence), U)
    p, se = brute_monte_carlo(problem, X1, U, 400_000, 2)
    assert abs(r.estimate - p) <= 4 * np.hypot(r.std_error, se)
    assert r.lower_bound <= p + 4 * se


def test_time_limit_returns_best_certified_so_far():
    problem = double_integrator()
    r = solve(problem, X1, "ftbu", Options(time_limit_s=0.02, max_points=1 << 16, tolerance=1e-5)).results[0]
    assert r.status == "time_limit"
    assert r.lower_bound is not None and 0.0 <= r.lower_bound <= 0.4344 + 0.002


def test_exact_one_without_noise():
    system = System(np.eye(2), np.eye(2), Gaussian(np.zeros(2), np.zeros((2, 2))))
    problem = Problem.reach_avoid(system, 4, Box([-1, -1], [1, 1]), Box([-3, -3], [3, 3]),
                                  Box([-0.1, -0.1], [0.1, 0.1]))
    r = solve(problem, [2.0, -2.0], "ftbu").results[0]
    assert r.lower_bound == 1.0
    assert np.allclose(np.asarray(r.input_sequence).sum(axis=0) + [2.0, -2.0], 0.0, atol=0.1)


def test_monte_carlo_check_option():
    """Consistency check: ``mc_samples`` reports the engine's own Monte Carlo (the truths are the
    test-written simulations of the other tests here)."""
    r = solve(double_integrator(), X1, "chance", Options(mc_samples=20_000)).results[0]
    assert r.mc_estimate is not None and r.mc_std_error > 0
    assert r.lower_bound <= r.mc_estimate + 4 * r.mc_std_error


def test_overflowing_dynamics_are_refused_not_answered_with_nan():
    system = System(1e200 * np.eye(2), np.eye(2), Gaussian(np.zeros(2), np.eye(2)))
    problem = Problem.reach_avoid(system, 3, Box([-1, -1], [1, 1]), Box([-2, -2], [2, 2]), Box([-1, -1], [1, 1]))
    with pytest.raises(ValueError, match="overflow"):
        solve(problem, [0.0, 0.0], "ftbu")


def test_boole_bound_never_rounds_up_to_one_under_noise():
    """Far-away constraints: every violation probability underflows, yet r < 1 under Gaussian noise."""
    system = System(np.eye(2), np.eye(2), Gaussian(np.zeros(2), 1e-6 * np.eye(2)))
    problem = Problem.reach_avoid(system, 2, Box([-1, -1], [1, 1]), Box([-50, -50], [50, 50]),
                                  Box([-40, -40], [40, 40]))
    r = solve(problem, [0.0, 0.0], "chance").results[0]
    assert r.lower_bound < 1.0 and r.lower_bound > 1.0 - 1e-12


@pytest.mark.slow
def test_a_capped_final_set_says_why_its_margin_misses_the_tolerance():
    """max_points can keep the final set below what the tolerance asks: the margin is then over the tolerance,
    the bound still honest, and the result says that cap did it."""
    problem = double_integrator()
    U = np.asarray(solve(problem, X1, "ftbu", Options(seed=0)).results[0].input_sequence)     # P about 0.43
    r = solve(problem, X1, "ftbu", Options(seed=1, tolerance=1e-4, max_points=256), input_sequence=U).results[0]
    assert r.estimate - r.lower_bound > 1e-4 and r.status == "checked"
    assert "options.max_points" in r.message and f"{r.samples:,} points" in r.message
    full = solve(problem, X1, "ftbu", Options(seed=1, tolerance=1e-3), input_sequence=U).results[0]
    assert full.estimate - full.lower_bound <= 1e-3 and full.message is None


@pytest.mark.parametrize(("tolerance", "per_randomization"), [(1e-4, 4608), (8e-4, 640)])
def test_a_final_set_over_the_memory_budget_is_drawn_piece_by_piece_not_capped(tolerance, per_randomization):
    """The same points drawn in pieces instead of kept: the same estimate and bound, to the last bit (18 blocks
    of 256 points per randomization; 2 and a half)."""
    problem = double_integrator()
    U = np.asarray(solve(problem, X1, "ftbu", Options(seed=0)).results[0].input_sequence)
    kept = solve(problem, X1, "ftbu", Options(seed=1, tolerance=tolerance), input_sequence=U).results[0]
    drawn = solve(problem, X1, "ftbu", Options(seed=1, tolerance=tolerance, memory_mb=0.5),
                  input_sequence=U).results[0]
    assert kept.samples == 8 * per_randomization
    assert (drawn.lower_bound, drawn.estimate, drawn.std_error, drawn.samples) == \
        (kept.lower_bound, kept.estimate, kept.std_error, kept.samples)
    assert drawn.status == kept.status == "checked" and drawn.message is None


def _sized_for_30_s() -> tuple[Problem, np.ndarray, np.ndarray, Options, float]:
    """A given plan whose tolerance asks for a final set far longer than the stops below allow (several seconds),
    and its truth; solved once quickly first (compiled kernels, the pilots' point sets)."""
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    solve(case.problem(), x0, "ftbu", Options(seed=2), input_sequence=U)
    return case.problem(), x0, U, Options(seed=2, tolerance=1e-5, max_points=1 << 22), case.truth(x0, U)


def test_a_final_set_cut_by_the_task_deadline_is_certified_on_the_points_finished():
    """The task's deadline stops the final set in the middle: the bound comes from the first m points of every
    randomization (m whole blocks), with the margin of those points, and stays below the exact truth."""
    problem, x0, U, o, truth = _sized_for_30_s()
    stop.begin(1.0)
    try:
        t0 = time.perf_counter()
        r = solve(problem, x0, "ftbu", o, input_sequence=U).results[0]
        took = time.perf_counter() - t0
    finally:
        stop.end()
    assert took < 1.0 + 1.0          # a piece is ~50 ms of weights; the rest is a loaded machine's slack
    assert r.status == "time_limit" and r.bound_source == "sampled"
    R = o.randomizations
    assert r.samples > 0 and r.samples % (R * 256) == 0 and r.samples < R * 2**22
    t = stats.t.ppf(o.confidence, R - 1)
    unseen = np.log(1.0 / (1.0 - o.confidence)) / r.samples
    assert 0.0 < r.lower_bound <= r.estimate * (1.0 - unseen) - t * r.std_error <= truth


def test_a_cancel_stops_the_final_set_at_once() -> None:
    problem, x0, U, o, _ = _sized_for_30_s()
    t0 = time.perf_counter()
    stop.begin(None, lambda: time.perf_counter() > t0 + 0.3)
    try:
        with pytest.raises(stop.Cancelled):
            solve(problem, x0, "ftbu", o, input_sequence=U)
    finally:
        stop.end()
    assert time.perf_counter() - t0 < 0.3 + 1.0
