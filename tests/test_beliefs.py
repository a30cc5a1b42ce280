"""Uncertain initial states (Gaussian beliefs) and candidate plans (issue 22), against independent truths.

Truths: tests/exact.py's density propagation started from the Gaussian density on the safe
interval (checked here against a plain simulation written in this file), products over decoupled
coordinates.  The full coverage runs (60 seeds given, 30+ optimized) are
``python -m bench.certificate_coverage --only belief``; these are the CI subset.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import worker.engine.solvers.ftbu as ftbu
from worker import Box, Laplace, Options, Problem, System, solve
from worker.engine.model.belief import Belief
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.reference import X1, double_integrator
from worker.testing import exact

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


def _simulated(case: exact.Decoupled, start: exact.GaussianStart, U: np.ndarray, samples: int,
               seed: int = 0) -> tuple[float, float]:
    """P(x0 in S and the tube) by plain simulation of the decoupled Gaussian system: (p, se)."""
    rng = np.random.default_rng(seed)
    x = start.mean + start.std * rng.standard_normal((samples, case.n))
    ok = np.all((x >= case.safe[:, 0]) & (x <= case.safe[:, 1]), axis=1)
    stds = np.array([nz.spec[1][1] for nz in case.noises])
    for k in range(case.horizon):
        x = case.a * x + case.b * U[k] + stds * rng.standard_normal((samples, case.n))
        box = case.target if k == case.horizon - 1 else case.safe
        ok &= np.all((x >= box[:, 0]) & (x <= box[:, 1]), axis=1)
    p = float(ok.mean())
    return p, float(np.sqrt(p * (1 - p) / samples))


def test_belief_truth_matches_simulation_and_converges() -> None:
    case, start, U = exact.belief_case()
    truth = case.belief_truth(start.mean, start.std, U)
    assert abs(truth - case.belief_truth(start.mean, start.std, U, nodes=40, panel=0.5)) < 1e-12
    p, se = _simulated(case, start, U, 200_000)
    assert 0.2 < truth < 0.9 and abs(truth - p) < 4.5 * se
    # the belief costs what its mass outside the safe set and its spread cost: below the point's truth
    assert truth < case.truth(start.mean, U)


@pytest.mark.parametrize("method", ["ftbu", "chance"])
def test_belief_bound_is_below_the_truth_and_close(method: str) -> None:
    case, start, U = exact.belief_case()
    c = exact.coverage(case, start, U, 0.9, 12, method)
    assert c.passed, f"{c.violations} of {c.seeds} above the exact truth"
    if method == "ftbu":
        assert c.close == c.seeds and c.sources == {"sampled"}


def test_belief_coverage_optimized() -> None:
    case, start, _ = exact.belief_case(seed=11)
    c = exact.coverage(case, start, None, 0.9, 8)
    assert c.passed and c.close >= 0.9 * c.seeds


def test_belief_sampled_path_coverage() -> None:
    """A Laplace disturbance: x0 drawn on every sampled trajectory, Clopper-Pearson against the exact truth."""
    case, x0, U = exact.scalar_case(exact.laplace(0.05, 0.2), a=0.9)
    start = exact.GaussianStart(x0, np.array([0.15]))
    c = exact.coverage(case, start, U, 0.9, 10, options={"tolerance": 1e-2})
    assert c.passed and c.sources == {"clopper_pearson"}


def test_belief_past_the_prioritized_rows_is_sampled(monkeypatch: pytest.MonkeyPatch) -> None:
    """More stacked rows than the prioritized estimator takes: the time-ordered recursion starts from a
    point, so a belief goes to the sampled path (x0 drawn per trajectory), still below the truth."""
    monkeypatch.setattr(ftbu, "MAX_ROWS", 20)          # the belief case has 3 + 30 rows
    case, start, U = exact.belief_case()
    belief = Belief(start.mean, np.diag(start.std ** 2))
    r = solve(case.problem(), belief, "ftbu", Options(confidence=0.99, tolerance=1e-2), input_sequence=U).results[0]
    truth = case.belief_truth(start.mean, start.std, U)
    assert r.bound_source == "clopper_pearson" and truth - 0.05 < float(r.lower_bound) <= truth  # type: ignore[arg-type]


def test_tiny_belief_agrees_with_the_point() -> None:
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    problem = case.problem()
    o = Options(confidence=0.9, seed=3)
    point = solve(problem, x0, "ftbu", o, input_sequence=U).results[0]
    tiny = solve(problem, Belief(x0, 1e-14 * np.eye(3)), "ftbu", o, input_sequence=U).results[0]
    assert tiny.x0 == point.x0 and tiny.x0_cov is not None
    assert abs(float(tiny.estimate) - float(point.estimate)) < 2e-4        # type: ignore[arg-type]
    assert abs(float(tiny.lower_bound) - float(point.lower_bound)) < 2e-3  # type: ignore[arg-type]


def test_belief_monte_carlo_check_draws_x0() -> None:
    case, start, U = exact.belief_case()
    belief = Belief(start.mean, np.diag(start.std ** 2))
    r = solve(case.problem(), belief, "chance", Options(mc_samples=200_000), input_sequence=U).results[0]
    truth = case.belief_truth(start.mean, start.std, U)
    assert r.mc_estimate is not None and r.mc_std_error is not None
    assert abs(r.mc_estimate - truth) < 4.5 * r.mc_std_error
    assert r.lower_bound is not None and r.lower_bound <= truth


def test_belief_mass_outside_the_safe_set_counts() -> None:
    """A mean outside S: a point query is infeasible (0), a belief still has the mass inside S."""
    case, start, U = exact.belief_case()
    mean = start.mean.copy()
    mean[0] = 1.05
    r = solve(case.problem(), Belief(mean, np.diag(start.std ** 2)), "ftbu", Options(confidence=0.9),
              input_sequence=U).results[0]
    truth = case.belief_truth(mean, start.std, U)
    assert 0.0 < float(r.lower_bound) <= truth and r.status == "checked"    # type: ignore[arg-type]
    assert solve(case.problem(), mean, "ftbu", input_sequence=U).results[0].status == "infeasible"


def test_belief_errors_name_the_field() -> None:
    case, start, U = exact.belief_case()
    problem = case.problem()
    bad = np.diag([0.01, -0.01, 0.01])
    with pytest.raises(InvalidProblem) as err:
        solve(problem, {"mean": start.mean, "cov": bad})
    assert err.value.loc == "x0.cov"
    with pytest.raises(InvalidProblem) as err:
        solve(problem, [{"mean": start.mean, "cov": np.eye(3)}, start.mean])
    assert err.value.loc == "x0" and "mix" in err.value.msg
    with pytest.raises(InvalidProblem, match="ftbu, chance and affine") as err:
        solve(problem, {"mean": start.mean, "cov": np.eye(3)}, "dp")
    assert err.value.loc == "x0"


# --- candidate plans ----------------------------------------------------------------------------------


def _candidates(K: int, seed: int = 0) -> np.ndarray:
    """K plans for the reference double integrator: a bang-coast-bang family around its FTBU-like shape."""
    rng = np.random.default_rng(seed)
    t = np.arange(10)
    plans = []
    for _ in range(K):
        a, b, c = rng.uniform(-0.6, 0.2), rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4)
        plans.append(np.clip(a + b * t / 9 + c * np.sin(t), -1.0, 1.0)[:, None])
    return np.array(plans)


def test_sixteen_candidates_in_one_request() -> None:
    """Each bound below its own Monte Carlo + 4 se, the best bound's candidate within 0.01 of the best
    Monte Carlo, the whole request well under half a second (after a warm-up: compiled kernels)."""
    problem = double_integrator()
    plans = _candidates(16)
    solve(problem, X1, "ftbu", Options(seed=1), input_sequences=plans[:2])
    t0 = time.perf_counter()
    res = solve(problem, X1, "ftbu", Options(seed=2, confidence=0.95), input_sequences=plans)
    elapsed = time.perf_counter() - t0
    assert [r.candidate for r in res.results] == list(range(16))
    mcs = []
    for r, U in zip(res.results, plans, strict=True):
        assert np.array_equal(np.array(r.input_sequence), U) and r.status == "checked"
        mc = exact_mc(problem, U)
        mcs.append(mc)
        assert float(r.lower_bound) <= mc[0] + 4 * mc[1]        # type: ignore[arg-type]
    best = int(np.argmax([float(r.lower_bound) for r in res.results]))   # type: ignore[arg-type]
    assert mcs[best][0] >= max(m[0] for m in mcs) - 0.01
    assert elapsed <= 0.5 * 3, f"{elapsed:.2f} s (0.5 s on an idle machine; this one is shared)"


def exact_mc(problem: Problem, U: np.ndarray, samples: int = 100_000) -> tuple[float, float]:
    """Plain simulation of the double integrator's tube, written here: (p, se)."""
    rng = np.random.default_rng(7)
    x = np.tile(np.asarray(X1, float), (samples, 1))
    ok = np.ones(samples, bool)
    L = np.linalg.cholesky(problem.system.disturbance.cov)
    for k in range(problem.horizon):
        x = x @ problem.As[k].T + U[k] @ problem.Bs[k].T + rng.standard_normal((samples, 2)) @ L.T
        ok &= problem.tube[k].contains(x)
    p = float(ok.mean())
    return p, float(np.sqrt(p * (1 - p) / samples))


def test_candidates_share_confidence_simultaneously() -> None:
    """simultaneous: each candidate is the single-plan answer at 1 - (1 - c) / K; off: at c."""
    problem = double_integrator()
    plans = _candidates(4, seed=3)
    o = Options(seed=5, confidence=0.9)
    together = solve(problem, X1, "ftbu", o, input_sequences=plans).results
    alone = [solve(problem, X1, "ftbu", Options(seed=5, confidence=1 - 0.1 / 4), input_sequence=U).results[0]
             for U in plans]
    assert [r.lower_bound for r in together] == [r.lower_bound for r in alone]
    separately = solve(problem, X1, "ftbu", Options(seed=5, confidence=0.9, simultaneous=False),
                       input_sequences=plans).results
    single = solve(problem, X1, "ftbu", o, input_sequence=plans[0]).results[0]
    assert separately[0].lower_bound == single.lower_bound


def test_candidates_from_a_belief_on_the_sampled_path() -> None:
    problem = Problem(System([[1.0]], [[0.5]], Laplace([0.05], [0.2])), 4, Box(np.array([-1.0]),
                      np.array([1.0])), (Box(np.array([-1.0]), np.array([1.0])),) * 3
                      + (Box(np.array([-0.5]), np.array([0.5])),), initial_set=Box(
                          np.array([-1.0]), np.array([1.0])))
    plans = np.array([[[0.0]] * 4, [[-0.4]] * 4])
    res = solve(problem, {"mean": [0.2], "cov": [[0.02]]}, "ftbu", Options(tolerance=1e-2), input_sequences=plans)
    assert [r.candidate for r in res.results] == [0, 1]
    noise = exact.laplace(0.05, 0.2)
    for r, U in zip(res.results, plans, strict=True):
        truth = exact.belief_probability(1.0, 0.5, 0.2, np.sqrt(0.02), (-1.0, 1.0), list(U[:, 0]), noise,
                                         [(-1.0, 1.0)] * 3 + [(-0.5, 0.5)])
        assert r.bound_source == "clopper_pearson" and float(r.lower_bound) <= truth   # type: ignore[arg-type]
