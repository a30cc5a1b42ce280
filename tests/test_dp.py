"""Grid DP (``method="dp"``) against independent computations.

References are closed forms (scipy.special.ndtr), quadrature (scipy.integrate.quad),
scipy's multivariate normal CDF, exact Gauss-Legendre density propagation
(tests/exact.py), a value iteration written in this module, and the converged
double-integrator value of the reference problem (0.479, docs/method.md; confirmed
by simulation); none of them calls the DP code.  Tests whose docstring says
"consistency check" compare the engine with itself (another path, its own
policy or matrices) and are not counted as truths.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import ndtr
from scipy.stats import multivariate_normal

from worker import Box, Gaussian, Options, Polytope, Problem, System, solve
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.problem import TimeLimitExceeded
from worker.engine.model.reference import X1, X2, chain, chain_problem, double_integrator
from worker.engine.solvers import dp
from worker.engine.solvers.dp import clear_cache, dp_policy, solve_dp
from worker.engine.support import stop
from worker.testing.exact import gaussian, tube_probability

CONVERGED = 0.479          # docs/method.md: V*(x1) = V*(x2), simulated fine-grid policy 0.4792 +- 0.0005
U21 = np.linspace(-1.0, 1.0, 21)   # the input grid input_spacing=0.1 must produce on [-1, 1]


def _values(problem: Problem, x0s, **options) -> list[float]:
    results, _, _, _ = solve_dp(problem, np.atleast_2d(np.asarray(x0s, float)), Options(**options), None)
    return [r.value for r in results]


def _interval_prob(lo: float, hi: float, mean, std: float):
    return ndtr((hi - mean) / std) - ndtr((lo - mean) / std)


@pytest.fixture(scope="module")
def fine() -> tuple[float, float]:
    """Double integrator at grid spacing 0.005 (the paper's finest), both test points in one solve."""
    v1, v2 = _values(double_integrator(), [X1, X2], grid_spacing=0.005, input_spacing=0.1)
    return v1, v2


# --------------------------------------------------------------------------- 1-D references

def test_one_step_matches_closed_form() -> None:
    """N = 1: V*(x0) = max_u P(l <= a x0 + b u + F w <= h), F w ~ N(F mu, F^2 var)."""
    a, b, F, mean, std = 0.9, 0.5, 2.0, 0.025, 0.15
    lo, hi = -0.5, 0.7
    system = System([[a]], [[b]], Gaussian([mean], [[std**2]]), F=[[F]])
    problem = Problem(system, 1, Box([-1.0], [1.0]), (Box([lo], [hi]),))
    x0s = np.array([[-1.5], [0.2], [1.6]])
    got = _values(problem, x0s, grid_spacing=0.005, input_spacing=0.1)
    for x0, v in zip(x0s[:, 0], got, strict=True):
        want = _interval_prob(lo, hi, a * x0 + b * U21 + F * mean, F * std).max()
        assert v == pytest.approx(want, abs=1e-3)


@pytest.mark.slow
def test_two_step_time_varying_matches_quadrature() -> None:
    """N = 2, LTV: V_1 in closed form, V_0 = max_u0 integral of V_1 against the Gaussian density."""
    a, b, std = (0.9, 1.1), (0.5, 0.3), 0.2
    k1, k2 = (-1.0, 1.0), (-0.4, 0.6)
    system = System([[[a[0]]], [[a[1]]]], [[[b[0]]], [[b[1]]]], Gaussian([0.0], [[std**2]]))
    problem = Problem(system, 2, Box([-1.0], [1.0]), (Box([k1[0]], [k1[1]]), Box([k2[0]], [k2[1]])))

    def v1(y: float) -> float:
        return float(_interval_prob(*k2, a[1] * y + b[1] * U21, std).max())

    # v1 has kinks where the best grid input switches: a[1] y + b[1] u passes the centre of k2 midway between inputs
    kinks = (0.5 * sum(k2) - b[1] * 0.5 * (U21[1:] + U21[:-1])) / a[1]
    kinks = kinks[(kinks > k1[0]) & (kinks < k1[1])]

    def v0(x0: float) -> float:
        best = 0.0
        for u in U21:
            m = a[0] * x0 + b[0] * u
            val, _ = quad(lambda y, m=m: v1(y) * np.exp(-0.5 * ((y - m) / std) ** 2), *k1, points=kinks, limit=200)
            best = max(best, val / (std * np.sqrt(2 * np.pi)))
        return best

    x0s = [-1.4, 0.3, 1.2]
    got = _values(problem, np.array(x0s)[:, None], grid_spacing=0.005, input_spacing=0.1)
    for x0, v in zip(x0s, got, strict=True):
        assert v == pytest.approx(v0(x0), abs=2e-3)


# --------------------------------------------------------------------------- 1-D truths that resolve 1e-4
# The scheme (cell averages, multilinear interpolation) is second order: against the truths below the
# error measured 0.59 h^2 (one input) and 1.2 h^2 (21 inputs) for h = 0.01 ... 0.00125.  So the
# tolerance is 2 h^2 (1.25e-5 at h = 0.0025), far inside a DP error of 1e-4.  The kernel is truncated
# at 8 standard deviations: at the default 4 the truncated tails alone move these values by ~1.5e-4.

H_FINE = 0.0025
SIGMAS = 8.0
STD, GAIN, STEPS = 0.3, 0.5, 6
SAFE, TARGET = (-1.0, 1.0), (0.1, 0.7)


def _chain_1d(input_set: Box) -> Problem:
    """x_{k+1} = x_k + 0.5 u_k + w_k, w ~ N(0, 0.3^2): S = [-1, 1] for k < 6, T = [0.1, 0.7] at k = 6."""
    system = System([[1.0]], [[GAIN]], Gaussian([0.0], [[STD**2]]))
    tube = (Box([SAFE[0]], [SAFE[1]]),) * (STEPS - 1) + (Box([TARGET[0]], [TARGET[1]]),)
    return Problem(system, STEPS, input_set, tube, initial_set=Box([SAFE[0]], [SAFE[1]]))


@pytest.mark.slow
def test_single_input_value_is_the_exact_open_loop_probability() -> None:
    """U = {u}: every policy is the constant plan, so V*(x0) is its probability, computed exactly by
    Gauss-Legendre density propagation (tests/exact.py, ~1e-15); the intermediate safe sets matter."""
    u = 0.3
    x0s = np.array([-0.7, 0.0, 0.8])
    truth = [tube_probability(1.0, GAIN, x0, [u] * STEPS, gaussian(0.0, STD), [SAFE] * (STEPS - 1) + [TARGET],
                              nodes=40) for x0 in x0s]
    got = _values(_chain_1d(Box([u], [u])), x0s[:, None], grid_spacing=H_FINE, disturbance_sigmas=SIGMAS)
    assert np.abs(np.subtract(got, truth)).max() <= 2 * H_FINE**2, (got, truth)


def _value_iteration(x0s: np.ndarray, per_unit: int) -> np.ndarray:
    """V*(x0) over the 21-point input grid by value iteration on a grid of S with spacing 1 / per_unit.

    V_{N-1} is exact (normal CDFs); earlier steps integrate V_{k+1} (zero off S: the safe-set mask)
    against the Gaussian density by the trapezoid rule.  With a = 1 and b u a multiple of the
    spacing, every next-state mean is a grid point, so there is no interpolation; a discrete
    correlation gives the integral at every mean at once.
    """
    h = 1.0 / per_unit
    y = np.linspace(SAFE[0], SAFE[1], int(round((SAFE[1] - SAFE[0]) * per_unit)) + 1)
    w = np.full(y.size, h)
    w[0] = w[-1] = h / 2
    shifts = np.rint(GAIN * U21 / h).astype(int)
    assert np.allclose(shifts * h, GAIN * U21)
    V = np.max([_interval_prob(*TARGET, y + GAIN * u, STD) for u in U21], axis=0)
    K = int(np.ceil(10 * STD / h)) + y.size          # offsets reached from any grid mean
    kernel = np.exp(-0.5 * (np.arange(-K, K + 1) * h / STD) ** 2) / (STD * np.sqrt(2 * np.pi))
    index = np.arange(y.size)
    for _ in range(STEPS - 2):
        # G[i + K] = sum_j w_j V_j phi(y_j - y_i): the expectation from mean y_i (i may leave the grid)
        G = np.convolve(w * V, kernel, mode="full")
        V = np.max([G[index + s + K] for s in shifts], axis=0)
    G = np.convolve(w * V, kernel, mode="full")
    start = np.rint((x0s - y[0]) / h).astype(int)
    assert np.allclose(y[0] + start * h, x0s)
    return np.max([G[start + s + K] for s in shifts], axis=0)


@pytest.mark.slow
def test_value_matches_an_independent_value_iteration() -> None:
    """A real input set: the DP against a numpy value iteration written here (no engine code)."""
    x0s = np.array([-0.7, 0.0, 0.35, 0.8])
    truth = _value_iteration(x0s, 2000)
    assert np.abs(truth - _value_iteration(x0s, 1000)).max() < 1e-6       # the reference has converged
    got = _values(_chain_1d(Box([-1.0], [1.0])), x0s[:, None], grid_spacing=H_FINE, input_spacing=0.1,
                  disturbance_sigmas=SIGMAS)
    assert np.abs(np.subtract(got, truth)).max() <= 2 * H_FINE**2, (got, truth)


# --------------------------------------------------------------------------- double integrator

@pytest.mark.slow
def test_symmetric_and_converged(fine: tuple[float, float]) -> None:
    v1, v2 = fine
    assert v1 == pytest.approx(v2, abs=1e-6)
    assert v1 == pytest.approx(CONVERGED, abs=0.005)


@pytest.mark.slow
def test_coarse_grids_converge_to_fine_value(fine: tuple[float, float]) -> None:
    problem = double_integrator()
    errors = [abs(_values(problem, X1, grid_spacing=h, input_spacing=0.1)[0] - fine[0])
              for h in (0.1, 0.05, 0.025, 0.0125)]
    assert all(e2 < e1 for e1, e2 in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 2e-3


@pytest.mark.slow
def test_simulated_policy_achieves_dp_value() -> None:
    """Consistency check: closed-loop Monte Carlo of the DP's own policy (the engine's per-step
    matrices) achieves the DP value; the truth here is the converged value 0.479."""
    problem = double_integrator()
    policy = dp_policy(problem, Options(grid_spacing=0.01, input_spacing=0.1))
    value = policy.value(X1)
    rng = np.random.default_rng(7)
    runs = 40_000
    x = np.tile(X1, (runs, 1))
    alive = np.ones(runs, dtype=bool)
    for k in range(problem.horizon):
        u = policy.action(k, x)
        x = x @ problem.As[k].T + u @ problem.Bs[k].T + 0.1 * rng.standard_normal((runs, 2))
        alive &= problem.tube[k].contains(x)
    hit = alive.mean()
    assert abs(hit - value) < 4 * np.sqrt(hit * (1 - hit) / runs) + 0.005
    assert value == pytest.approx(CONVERGED, abs=0.005)


def test_first_input_pushes_back_into_the_safe_set() -> None:
    """x1 moves up towards x_2 = 1 at speed 0.9: brake with u = -1; x2 is the mirror image."""
    results, _, _, _ = solve_dp(double_integrator(), np.array([X1, X2]), Options(grid_spacing=0.05), None)
    assert results[0].first_input == [-1.0]
    assert results[1].first_input == [1.0]
    assert all(r.status == "optimal" and r.lower_bound is None for r in results)


# --------------------------------------------------------------------------- kernels and sets

def _one_step_2d(cov: np.ndarray, F: np.ndarray, target) -> Problem:
    A, B = chain(2)
    system = System(A, B, Gaussian(np.zeros(F.shape[1]), cov), F=F)
    return Problem(system, 1, Box([-1.0], [1.0]), (target,))


X0 = np.array([0.5, 0.3])      # next x_1 about 0.53: just outside the targets below, values well inside (0, 1)


def _means(problem: Problem, x0: np.ndarray) -> np.ndarray:
    return (problem.As[0] @ x0)[None, :] + U21[:, None] * problem.Bs[0][:, 0][None, :]


def test_correlated_disturbance_matches_multivariate_cdf() -> None:
    cov = 0.01 * np.array([[1.0, 0.6], [0.6, 1.0]])
    lo, hi = np.array([-0.5, -0.3]), np.array([0.5, 0.6])
    problem = _one_step_2d(cov, np.eye(2), Box(lo, hi))
    want = max(multivariate_normal(m, cov).cdf(hi, lower_limit=lo) for m in _means(problem, X0))
    assert _values(problem, X0, grid_spacing=0.01)[0] == pytest.approx(want, abs=2e-3)


def test_singular_disturbance_along_a_diagonal() -> None:
    """F w = (w, w): P(y + (w, w) in box) is one interval probability for the scalar w."""
    lo, hi = np.array([-0.5, -0.3]), np.array([0.5, 0.6])
    problem = _one_step_2d(np.array([[0.01]]), np.array([[1.0], [1.0]]), Box(lo, hi))
    m = _means(problem, X0)
    want = _interval_prob(np.max(lo - m, axis=1), np.min(hi - m, axis=1), 0.0, 0.1).max()
    assert _values(problem, X0, grid_spacing=0.01)[0] == pytest.approx(want, abs=2e-3)


def test_disturbance_on_one_axis_only() -> None:
    """F w = (0, w): a delta kernel along x_1 and a Gaussian along x_2."""
    lo, hi = np.array([-0.5, -0.3]), np.array([0.5, 0.6])
    problem = _one_step_2d(np.array([[0.01]]), np.array([[0.0], [1.0]]), Box(lo, hi))
    x0 = np.array([0.05, 0.45])
    m = _means(problem, x0)
    assert np.all((m[:, 0] > lo[0]) & (m[:, 0] < hi[0]))    # x_1 stays well inside: indicator 1
    want = _interval_prob(lo[1], hi[1], m[:, 1], 0.1).max()
    assert _values(problem, x0, grid_spacing=0.01)[0] == pytest.approx(want, abs=2e-3)


def test_oblique_polytope_target_matches_rotated_box() -> None:
    """The diamond |x_1| + |x_2| <= r is a box of half-width r / sqrt 2 in 45-degree coordinates."""
    r = 0.6
    diamond = Polytope([[1, 1], [1, -1], [-1, 1], [-1, -1]], [r, r, r, r])
    problem = _one_step_2d(0.01 * np.eye(2), np.eye(2), diamond)
    z = _means(problem, X0) @ (np.array([[1, 1], [1, -1]]).T / np.sqrt(2))
    half = r / np.sqrt(2)
    want = np.prod(_interval_prob(-half, half, z, 0.1), axis=1).max()
    assert _values(problem, X0, grid_spacing=0.01)[0] == pytest.approx(want, abs=2e-3)


@pytest.mark.slow
def test_polytopes_equal_to_boxes_give_the_box_values() -> None:
    """Consistency check: a polytope equal to a box takes the polytope path to the box path's values."""
    box = double_integrator()
    target = Polytope([[2, 0], [0, 1], [-1, 0], [0, -3]], [1.0, 0.5, 0.5, 1.5])   # [-0.5, 0.5]^2, scaled rows
    inputs = Polytope([[1.0], [-1.0]], [1.0, 1.0])
    poly = Problem.reach_avoid(box.system, box.horizon, inputs, box.initial_set, target)
    opts = dict(grid_spacing=0.025, input_spacing=0.1)
    assert _values(poly, [X1, X2], **opts) == pytest.approx(_values(box, [X1, X2], **opts), abs=1e-12)


# --------------------------------------------------------------------------- contract

def test_errors_name_the_problem() -> None:
    A, B = chain(5)
    five = Problem.reach_avoid(System(A, B, Gaussian(np.zeros(5), 0.01 * np.eye(5))), 3, Box([-1.0], [1.0]),
                               Box(-np.ones(5), np.ones(5)), Box(-0.5 * np.ones(5), 0.5 * np.ones(5)))
    with pytest.raises(InvalidProblem, match=r"^method: dp: state dimension 5 > 4"):
        solve_dp(five, np.zeros((1, 5)), Options(), None)
    di = double_integrator()
    slab = Polytope([[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0])
    unbounded = Problem.reach_avoid(di.system, 3, di.input_set, slab, di.tube[-1])
    with pytest.raises(InvalidProblem, match=r"^tube\[0\]: dp needs bounded sets; unbounded in x_2"):
        solve_dp(unbounded, X1[None], Options(), None)
    with pytest.raises(InvalidProblem, match="^options.grid_spacing") as info:
        solve_dp(di, X1[None], Options(grid_spacing=0.001, memory_mb=1.0), None)
    cells = int(re.search(r"(\d+) cells", str(info.value)).group(1))
    mb = float(re.search(r"about ([\d.]+) MB", str(info.value)).group(1))
    assert cells >= 2001**2                      # at least S = [-1, 1]^2 at spacing 0.001
    assert mb >= cells * 8 / 2**20               # at least one float64 per cell
    with pytest.raises(InvalidProblem, match=r"2000000001 inputs needs about"):     # refused before any allocation
        solve_dp(di, X1[None], Options(input_spacing=1e-9), None)
    with pytest.raises(InvalidProblem, match="^options.grid_spacing"):
        solve_dp(di, X1[None], Options(grid_spacing=[0.1, 0.1, 0.1]), None)


def test_cache_reuse_infeasible_and_grid_info() -> None:
    """Consistency check of the contract: cache reuse, infeasible x0, the grid actually used, V_0 on the grid."""
    clear_cache()
    problem = double_integrator()
    opts = Options(grid_spacing=[0.05, 0.04], input_spacing=0.3, return_value_function=True)
    x0s = np.array([X1, [1.5, 0.0]])
    first = solve(problem, x0s, "dp", opts)
    again = solve(problem, x0s[:1], "dp", opts)
    assert not first.cache_hit and again.cache_hit and again.timing.precompute_s == 0.0
    assert again.results[0].value == first.results[0].value
    bad = first.results[1]
    assert bad.status == "infeasible" and bad.value == 0.0
    grid = first.grid
    assert grid.spacing == [0.05, 0.04]
    assert grid.input_counts == [8] and grid.input_spacing[0] == pytest.approx(2 / 7)   # ceil(2 / 0.3) + 1
    assert grid.lower[0] < -1.0 and grid.upper[1] > 1.0                                 # padded beyond S
    assert grid.cells == np.prod(grid.counts) and grid.memory_mb > 0
    vf = grid.value_function
    values = np.array(vf["values"])
    assert values.shape == tuple(grid.counts)
    assert values.max() <= 1.0 and values.min() >= 0.0
    i = int(np.argmin(np.abs(np.array(vf["axes"][0]) - X1[0])))
    j = int(np.argmin(np.abs(np.array(vf["axes"][1]) - X1[1])))
    on_grid = np.array([vf["axes"][0][i], vf["axes"][1][j]])
    assert values[i, j] == pytest.approx(solve(problem, on_grid, "dp", opts).results[0].value, abs=1e-9)


def test_value_function_slice_in_three_dimensions() -> None:
    problem = chain_problem(3, 1.0, 0.5, horizon=3)
    x0 = np.array([0.1, 0.2, -0.3])
    results, grid, _, _ = solve_dp(problem, x0[None], Options(grid_spacing=0.1, return_value_function=True), None)
    vf = grid.value_function
    assert np.array(vf["values"]).shape == (grid.counts[0], grid.counts[1])
    assert vf["fixed"] == {"dims": [2], "values": [-0.3]}
    assert 0.0 < results[0].value <= 1.0


def test_time_limit_stops_the_dp_with_a_clear_error():
    """DP has no anytime answer: past time_limit_s it stops instead of running on."""
    with pytest.raises(TimeLimitExceeded, match="time_limit_s"):
        solve(double_integrator(), X1, "dp", Options(grid_spacing=0.0025, time_limit_s=0.05))


def _scalar_problem() -> Problem:
    """x_{k+1} = 0.9 x_k + u_k + w_k, w ~ N(0, 0.04): a 1-D grid (its blur blocks overlap by the filter)."""
    system = System(np.array([[0.9]]), np.array([[1.0]]), Gaussian(np.zeros(1), np.array([[0.04]])))
    return Problem.reach_avoid(system, 4, Box([-0.3], [0.3]), Box([-1.0], [1.0]), Box([-0.4], [0.4]))


@pytest.mark.parametrize("case", ["separable 2-D", "correlated 2-D", "1-D", "4-D"])
def test_blocks_of_grid_rows_give_the_same_values_to_the_last_bit(case: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Consistency check: a grid stepped, blurred and covered block of rows by block of rows (what lets a
    large grid stop inside a step) gives exactly the values of the grid in one piece."""
    problem, x0, options = {
        "separable 2-D": (double_integrator(), X1, {"grid_spacing": 0.02, "input_spacing": 0.25}),
        "correlated 2-D": (Problem(System(*chain(2), Gaussian(np.zeros(2), 0.01 * np.array([[1.0, 0.6], [0.6, 1.0]]))),
                                   3, Box([-1.0], [1.0]), (Box([-1.0, -1.0], [1.0, 1.0]),) * 2
                                   + (Box([-0.5, -0.5], [0.5, 0.5]),)), X0, {"grid_spacing": 0.02}),
        "1-D": (_scalar_problem(), np.array([0.2]), {"grid_spacing": 0.001, "input_spacing": 0.05}),
        "4-D": (chain_problem(4, 1.0, 0.5, horizon=3), np.zeros(4), {"grid_spacing": 0.2, "input_spacing": 1.0}),
    }[case]
    whole = solve_dp(problem, x0[None], Options(return_value_function=True, **options), None)
    clear_cache()
    monkeypatch.setattr(dp, "_BLOCK_CELLS", 97)        # a few grid rows per block, the last one partial
    blocked = solve_dp(problem, x0[None], Options(return_value_function=True, **options), None)
    clear_cache()
    assert whole[0][0].first_input == blocked[0][0].first_input
    a, b = (np.array(r[1].value_function["values"]) for r in (whole, blocked))
    if case in ("correlated 2-D", "1-D"):      # blocks that overlap by the kernel: FFTs of other sizes
        assert whole[0][0].value == pytest.approx(blocked[0][0].value, abs=1e-12)
        assert np.abs(a - b).max() <= 1e-12
    else:                                      # blocks across the filtered axis: the same arithmetic
        assert whole[0][0].value == blocked[0][0].value and np.array_equal(a, b)


def test_a_cancel_stops_the_dp_inside_a_value_iteration_step(monkeypatch: pytest.MonkeyPatch) -> None:
    """The stop is looked at between blocks of grid rows: told to stop ten looks before its first
    value-iteration step would be over (the last blocks of its interpolations), the DP stops inside that
    step, with no progress reported, with Cancelled."""
    monkeypatch.setattr(dp, "_BLOCK_CELLS", 97)
    problem, options = double_integrator(), Options(grid_spacing=0.02, input_spacing=0.25)
    looks: list[int] = []
    steps: list[int] = []

    def look(at: float = math.inf) -> bool:
        looks.append(1)
        return len(looks) > at
    stop.begin(None, look)
    try:
        solve_dp(problem, X1[None], options, lambda _f: steps.append(len(looks)))
    finally:
        stop.end()
        clear_cache()
    first = steps[0]               # the looks until the first step was over
    assert first > 100
    looks.clear()
    steps.clear()
    stop.begin(None, lambda: look(first - 10))
    try:
        with pytest.raises(stop.Cancelled):
            solve_dp(problem, X1[None], options, lambda _f: steps.append(len(looks)))
    finally:
        stop.end()
        clear_cache()
    assert steps == [] and first - 10 < len(looks) < first
