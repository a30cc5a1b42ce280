"""Non-Gaussian disturbances: validation, the sampled FTBU's certificate, and DP with their kernels.

Truth is an independent simulator written here from each type's definition (numpy
draws, never the package's ``sample``); the Clopper-Pearson bound is checked against
scipy's exact binomial interval.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from worker import (
    Box,
    Gaussian,
    GaussianMixture,
    Laplace,
    Options,
    Polytope,
    Problem,
    Samples,
    StudentT,
    System,
    Uniform,
    solve,
)
from worker.engine.estimators.sampled import clopper_pearson_lower, solve_sampled
from worker.engine.model.disturbances import disturbance_from_spec
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.reference import X1, chain, double_integrator
from worker.engine.solvers.ftbu import solve_open_loop

RNG_DATA = np.random.default_rng(12345)
SAMPLE_DATA = RNG_DATA.normal(0.0, 0.1, (4000, 2))   # Samples: iid N(0, 0.01 I) rows
MIX_COV = 0.0075 * np.eye(2) + 0.0025 * np.array([[0.0, -1.0], [-1.0, 0.0]])

TYPES = {
    "student_t": StudentT(np.zeros(2), 0.006 * np.eye(2), 5),
    "laplace": Laplace([0.01, 0.0], np.full(2, np.sqrt(0.005))),
    "uniform": Uniform([-0.17, -0.2], [0.17, 0.15]),
    "gaussian_mixture": GaussianMixture([0.5, 0.5], [[0.05, 0.05], [-0.05, -0.05]], [MIX_COV, MIX_COV]),
    "samples": Samples(SAMPLE_DATA),
}

FLOORS = {"student_t": 0.41, "laplace": 0.3, "uniform": 0.41, "gaussian_mixture": 0.41, "samples": 0.3}
"""Sanity floors on the bound (zero-mean cases near the Gaussian W* = 0.434; laplace drifts: DP gives 0.369)."""


def _draw(d, rng: np.random.Generator, size: int) -> np.ndarray:
    """Draws from the type's definition (for Samples: the Gaussian that generated the rows)."""
    if isinstance(d, StudentT):
        z = rng.standard_normal((size, d.dim)) @ np.linalg.cholesky(d.scale).T
        return d.mean + z / np.sqrt(rng.chisquare(d.dof, size) / d.dof)[:, None]
    if isinstance(d, Laplace):
        return rng.laplace(d.mean, d.scale, (size, d.dim))
    if isinstance(d, Uniform):
        return rng.uniform(d.lower, d.upper, (size, d.dim))
    if isinstance(d, GaussianMixture):
        comp = rng.random(size) < d.weights[0]
        a = rng.multivariate_normal(d.means[0], d.covs[0], size)
        b = rng.multivariate_normal(d.means[1], d.covs[1], size)
        return np.where(comp[:, None], a, b)
    if isinstance(d, Samples):
        return rng.normal(0.0, 0.1, (size, d.dim))
    assert isinstance(d, Gaussian)
    return rng.multivariate_normal(d.mean, d.cov, size)


def _truth(problem: Problem, x0, U, samples: int = 200_000, seed: int = 99) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    x = np.tile(np.asarray(x0, float), (samples, 1))
    ok = np.ones(samples, dtype=bool)
    for k in range(problem.horizon):
        w = _draw(problem.system.disturbance, rng, samples)
        x = x @ problem.As[k].T + U[k] @ problem.Bs[k].T + w @ problem.Fs[k].T
        s = problem.tube[k]
        ok &= np.all((x >= s.lower) & (x <= s.upper), axis=1)
    p = ok.mean()
    return float(p), float(np.sqrt(max(p * (1 - p), 1e-12) / samples))


def _double_integrator(d) -> Problem:
    A, B = chain(2)
    return Problem.reach_avoid(System(A, B, d), 10, Box([-1.0], [1.0]), Box([-1, -1], [1, 1]),
                               Box([-0.5, -0.5], [0.5, 0.5]))


def _one_d(d, F=None) -> Problem:
    return Problem.reach_avoid(System([[0.9]], [[0.5]], d, F=F), 5, Box([-1.0], [1.0]), Box([-1.0], [1.0]),
                               Box([-0.3], [0.3]))


ONE_D = {
    "student_t": StudentT([0.0], [[0.02]], 4),
    "laplace": Laplace([0.02], [0.1]),
    "uniform": Uniform([-0.25], [0.2]),
    "gaussian_mixture": GaussianMixture([0.3, 0.7], [[0.1], [-0.05]], [[[0.01]], [[0.02]]]),
    "samples": Samples(RNG_DATA.normal(0.0, 0.15, (3000, 1))),
}


# --------------------------------------------------------------------------- validation

@pytest.mark.parametrize(("make", "field"), [
    (lambda: StudentT([0, 0], np.eye(2), 0), "disturbance.dof"),
    (lambda: StudentT([0, 0], [[1, 2], [2, 1]], 3), "disturbance.scale"),
    (lambda: StudentT([0, np.nan], np.eye(2), 3), "disturbance.mean"),
    (lambda: Laplace([0, 0], [1, 0]), "disturbance.scale"),
    (lambda: Laplace([0, 0], [1]), "disturbance.scale"),
    (lambda: Uniform([0, 1], [1, 0.5]), "disturbance.upper"),
    (lambda: Uniform([0, -np.inf], [1, 1]), "disturbance.lower"),
    (lambda: GaussianMixture([0.5, 0.6], [[0.0], [1.0]], [[[1.0]], [[1.0]]]), "disturbance.weights"),
    (lambda: GaussianMixture([1.5, -0.5], [[0.0], [1.0]], [[[1.0]], [[1.0]]]), "disturbance.weights"),
    (lambda: GaussianMixture([0.5, 0.5], [[0.0], [1.0]], [[[1.0]], [[-1.0]]]), "disturbance.covs[1]"),
    (lambda: GaussianMixture([0.5, 0.5], [[0.0], [1.0]], [[[1.0]]]), "disturbance.covs"),
    (lambda: Samples(np.zeros((199, 2))), "disturbance.samples"),
])
def test_validation_names_the_field(make, field):
    with pytest.raises(InvalidProblem) as info:
        make()
    assert info.value.loc == f"system.{field}"


def test_degenerate_uniform_coordinate_and_moments():
    d = Uniform([0.0, 1.0], [2.0, 1.0])
    w = d.sample(np.random.default_rng(0), 1000)
    assert np.all(w[:, 1] == 1.0) and np.allclose(d.covariance(), np.diag([1 / 3, 0.0]))
    with pytest.raises(InvalidProblem, match=r"^system\.disturbance\.dof:"):
        StudentT([0.0], [[1.0]], 2).covariance()
    for d in TYPES.values():
        assert np.allclose(d.covariance(), 0.01 * np.eye(2), atol=1.5e-3)
        assert d.key() != Gaussian(np.zeros(2), np.eye(2)).key()


def test_chance_method_needs_gaussian_and_keys_differ():
    p = _double_integrator(TYPES["laplace"])
    with pytest.raises(InvalidProblem, match="^method:"):
        solve(p, X1, "chance")
    assert p.key() != _double_integrator(Laplace([0.0, 0.0], np.full(2, np.sqrt(0.005)))).key()


def test_clopper_pearson_matches_scipy_exact():
    for k, n in ((0, 50), (37, 50), (50, 50), (4321, 10_000)):
        want = binomtest(k, n, alternative="greater").proportion_ci(confidence_level=0.99, method="exact").low
        assert clopper_pearson_lower(k, n, 0.99) == pytest.approx(want, rel=1e-9, abs=1e-12)


# --------------------------------------------------------------------------- sampled FTBU

@pytest.mark.slow
def test_gaussian_through_sampled_path_agrees_with_genz():
    problem = double_integrator()
    opts = Options(seed=4, tolerance=2e-3)
    r = solve_sampled(problem, X1[None], opts)[0][0]
    assert r.bound_source == "clopper_pearson" and r.chance_bound is None
    U = np.asarray(r.input_sequence)
    g = solve_open_loop(problem, X1[None], opts, given=U)[0][0]
    assert abs(r.estimate - g.estimate) <= 4 * np.hypot(r.std_error, g.std_error)
    assert r.lower_bound <= g.estimate + 4 * g.std_error
    assert r.lower_bound >= 0.425                   # near W* = 0.434 (reference values, docs/method.md)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(TYPES))
def test_certified_bound_below_truth(name):
    d = TYPES[name]
    problem = _double_integrator(d)
    r = solve(problem, X1, "ftbu", Options(seed=2, tolerance=5e-3)).results[0]
    U = np.asarray(r.input_sequence)
    assert problem.input_feasible(U) and r.status == "optimal"
    p, se = _truth(problem, X1, U)
    assert r.lower_bound <= p + 4 * se
    assert r.lower_bound >= FLOORS[name]
    assert r.chance_bound is None
    if name == "samples":
        assert r.bound_source == "clopper_pearson_holdout" and "held-out" in r.message
        assert r.samples == (SAMPLE_DATA.shape[0] - SAMPLE_DATA.shape[0] // 4) // 10
    else:
        assert r.bound_source == "clopper_pearson" and abs(r.estimate - p) <= 4 * np.hypot(se, r.std_error)


@pytest.mark.slow
def test_given_plan_infeasible_x0_and_time_limit():
    problem = _double_integrator(TYPES["laplace"])
    U = np.zeros((10, 1))
    r = solve(problem, X1, "ftbu", Options(seed=1, tolerance=5e-3), input_sequence=U).results[0]
    assert r.status == "checked" and np.array_equal(np.asarray(r.input_sequence), U)
    p, se = _truth(problem, X1, U)
    assert r.lower_bound <= p + 4 * se and abs(r.estimate - p) <= 4 * np.hypot(se, r.std_error)
    out = solve(problem, [1.5, 0.0], "ftbu").results[0]
    assert out.status == "infeasible" and out.lower_bound == 0.0
    quick = solve(problem, X1, "ftbu", Options(time_limit_s=0.01)).results[0]
    assert quick.status == "time_limit" and 0.0 <= quick.lower_bound <= 0.45
    assert problem.input_feasible(np.asarray(quick.input_sequence))
    samples = _double_integrator(TYPES["samples"])
    checked = solve(samples, X1, "ftbu", Options(seed=1), input_sequence=U).results[0]
    assert checked.samples == SAMPLE_DATA.shape[0] // 10 and "all samples" in checked.message


def test_too_few_samples_for_horizon():
    d = Samples(np.zeros((200, 1)))
    problem = Problem.reach_avoid(System([[1.0]], [[1.0]], d), 160, Box([-1.0], [1.0]), Box([-1.0], [1.0]),
                                  Box([-1.0], [1.0]))
    with pytest.raises(InvalidProblem, match=r"^system\.disturbance\.samples:"):
        solve(problem, [0.0], "ftbu")


# --------------------------------------------------------------------------- DP

@pytest.mark.slow
@pytest.mark.parametrize("name", list(ONE_D))
def test_dp_value_above_ftbu_bound_one_d(name):
    problem = _one_d(ONE_D[name])
    x0 = np.array([[0.6], [-0.4]])
    dp = solve(problem, x0, "dp", Options(grid_spacing=0.005, input_spacing=0.05))
    ft = solve(problem, x0, "ftbu", Options(seed=3, tolerance=5e-3))
    for v, r in zip(dp.results, ft.results, strict=True):
        p, se = _truth(problem, r.x0, np.asarray(r.input_sequence), 100_000, 5)
        assert v.value >= r.lower_bound - 0.01
        assert v.value >= p - 4 * se - 0.01          # closed-loop value >= any open-loop plan's truth
        assert v.value <= 1.0


@pytest.mark.slow
def test_dp_exact_and_monte_carlo_kernels_agree():
    """Diagonal F uses exact CDF differences, a rotated-then-unrotated F the histogram: same DP value."""
    d = Laplace([0.0, 0.0], [0.07, 0.07])
    A, B = chain(2)
    opts = Options(grid_spacing=0.02, input_spacing=0.1)

    def dp(F):
        p = Problem.reach_avoid(System(A, B, d, F=F), 5, Box([-1.0], [1.0]), Box([-1, -1], [1, 1]),
                                Box([-0.5, -0.5], [0.5, 0.5]))
        return solve(p, X1, "dp", opts)

    exact, mc = dp(np.eye(2)), dp(np.array([[1.0, 1e-12], [0.0, 1.0]]))
    assert exact.grid.kernel == "separable" and mc.grid.kernel == "general"
    assert mc.results[0].value == pytest.approx(exact.results[0].value, abs=5e-3)


@pytest.mark.slow
def test_dp_gaussian_path_unchanged_against_mixture_of_one():
    """A one-component mixture (histogram kernel) reproduces the Gaussian DP (quadrature kernel)."""
    g = _double_integrator(Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    m = _double_integrator(GaussianMixture([1.0], [[0.0, 0.0]], [0.01 * np.eye(2)]))
    opts = Options(grid_spacing=0.02, input_spacing=0.1)
    assert solve(m, X1, "dp", opts).results[0].value == pytest.approx(solve(g, X1, "dp", opts).results[0].value,
                                                                      abs=5e-3)


def test_disturbance_from_json_spec():
    specs = [
        {"type": "gaussian", "mean": [0.0], "cov": [[1.0]]},
        {"type": "student_t", "mean": [0.0], "scale": [[1.0]], "dof": 5},
        {"type": "laplace", "mean": [0.0], "scale": [1.0]},
        {"type": "uniform", "lower": [0.0], "upper": [1.0]},
        {"type": "gaussian_mixture", "weights": [1.0], "means": [[0.0]], "covs": [[[1.0]]]},
        {"type": "samples", "samples": [[0.0]] * 200},
    ]
    for spec in specs:
        assert disturbance_from_spec(spec).dim == 1
    with pytest.raises(InvalidProblem, match=r"^system\.disturbance\.type:"):
        disturbance_from_spec({"type": "cauchy"})
    with pytest.raises(InvalidProblem, match=r"^system\.disturbance\.dof:"):
        disturbance_from_spec({"type": "student_t", "mean": [0.0], "scale": [[1.0]]})


@pytest.mark.slow
def test_polytope_inputs_time_varying_and_rectangular_F():
    """SLSQP path, LTV A, F of 2 x 1 (p = 1 < n): bound honest, plan exactly feasible, warm start used."""
    A = [np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[1.0, 0.1], [0.0, 0.95]])] * 3
    B = np.array([[0.05, 0.0], [0.0, 0.1]])
    d = StudentT([0.0], [[0.02]], 4)
    diamond = Polytope([[1, 1], [-1, 1], [1, -1], [-1, -1]], [1.0] * 4)
    problem = Problem.reach_avoid(System(A, B, d, F=[[0.3], [1.0]]), 6, diamond, Box([-1, -1], [1, 1]),
                                  Box([-0.3, -0.3], [0.3, 0.3]))
    x0 = np.array([0.5, -0.4])
    r = solve(problem, x0, "ftbu", Options(seed=8, tolerance=5e-3)).results[0]
    U = np.asarray(r.input_sequence)
    assert problem.input_feasible(U)
    p, se = _truth(problem, x0, U)
    assert r.lower_bound <= p + 4 * se and abs(r.estimate - p) <= 4 * np.hypot(se, r.std_error)
    zero = _truth(problem, x0, np.zeros((6, 2)))[0]
    assert r.lower_bound > zero + 0.1             # the optimizer did something
