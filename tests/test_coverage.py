"""Certificates against exact truths (tests/exact.py): coverage over seeds, the margin, independence.

The full runs (every path, both confidences, 200+ seeds) are ``python -m bench.certificate_coverage``;
these are the CI subset, chosen among the configurations that failed before the
margin floor (docs/certificates.md has the before/after table).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import integrate, stats

import worker.engine.estimators.sampled as sampled
import worker.engine.solvers.ftbu as ftbu
from worker import Box, Gaussian, Options, Polytope, Problem, QueryResult, System, solve
from worker.engine.model.errors import InvalidProblem
from worker.testing import exact

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

NOISES = {"gaussian": exact.gaussian(0.0, 0.3), "laplace": exact.laplace(0.05, 0.2),
          "uniform": exact.uniform(-0.4, 0.5), "student_t": exact.student_t(0.0, 0.09, 3.0)}


# --- the truths themselves ---------------------------------------------------------------------------------

@pytest.mark.parametrize("name", NOISES)
def test_exact_converges_by_doubling(name: str) -> None:
    """Doubling the nodes and halving the panels changes nothing above 1e-12."""
    a, horizon = (1.0, 7) if name == "uniform" else (0.9, 10)     # uniform: panels grow ~N^2, so fewer steps
    case, x0, U = exact.scalar_case(NOISES[name], a=a, horizon=horizon)
    coarse, fine = case.truth(x0, U), case.truth(x0, U, nodes=40, panel=0.5)
    assert 0.05 < coarse < 0.95
    assert abs(coarse - fine) < 1e-12


@pytest.mark.parametrize("name", ["laplace", "uniform"])
def test_exact_matches_adaptive_quadrature(name: str) -> None:
    """N = 2: the nested integral by scipy's adaptive quadrature, split at the kinks by hand."""
    nz = NOISES[name]
    dist = stats.laplace(0.05, 0.2) if name == "laplace" else stats.uniform(-0.4, 0.9)
    m1, m2 = 0.2 + 0.5 * 0.3, 0.5 * -0.2          # a = 1: x1 = x0 + b u0 + w, x2 = x1 + b u1 + w
    kinks = [0.05] if name == "laplace" else [-0.4, 0.5]
    points = [m1 + k for k in kinks] + [e - m2 - k for e in (-0.5, 0.5) for k in kinks]

    def f(x: float) -> float:
        return dist.pdf(x - m1) * (dist.cdf(0.5 - x - m2) - dist.cdf(-0.5 - x - m2))
    ref = integrate.quad(f, -1.0, 1.0, points=[p for p in points if -1 < p < 1], epsabs=1e-14, limit=200)[0]
    got = exact.tube_probability(1.0, 0.5, 0.2, [0.3, -0.2], nz, [(-1.0, 1.0), (-0.5, 0.5)])
    assert abs(got - ref) < 1e-12


def test_exact_decoupled_matches_simulation() -> None:
    """The product of 1-D truths against plain simulation of the n-D system, written here."""
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    rng = np.random.default_rng(0)
    S = 400_000
    x = np.tile(x0, (S, 1))
    ok = np.ones(S, bool)
    stds = np.array([nz.spec[1][1] for nz in case.noises])
    for k in range(case.horizon):
        x = case.a * x + case.b * U[k] + stds * rng.standard_normal((S, 3))
        box = case.target if k == case.horizon - 1 else case.safe
        ok &= np.all((x >= box[:, 0]) & (x <= box[:, 1]), axis=1)
    p = ok.mean()
    assert abs(case.truth(x0, U) - p) < 4.5 * np.sqrt(p * (1 - p) / S)


# --- coverage over seeds (the claim itself) ----------------------------------------------------------------

def _numbers(r: QueryResult) -> tuple[float, float, float, int]:
    """(lower_bound, estimate, std_error, samples) of a sampled answer."""
    assert r.lower_bound is not None and r.estimate is not None and r.std_error is not None and r.samples
    return r.lower_bound, r.estimate, r.std_error, r.samples


def _check(c: exact.Coverage) -> None:
    assert c.passed, f"{c.violations} of {c.seeds} bounds above the exact truth (at most {c.limit} allowed)"


def test_coverage_prioritized_tiny_standard_error() -> None:
    """n = 10, 100 stacked rows, r ~ 0.91, std_error ~ 1e-9: the issue's failure (27 of 30 above before)."""
    case, x0, U = exact.gaussian_case(10, (0.05, 0.1), 0.5)
    c = exact.coverage(case, x0, U, 0.9, 20)
    assert c.sources == {"sampled"}
    _check(c)


def test_coverage_prioritized_moderate() -> None:
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    _check(exact.coverage(case, x0, U, 0.9, 40))


def test_coverage_time_ordered(monkeypatch: pytest.MonkeyPatch) -> None:
    """The time-ordered estimator (the prioritized one's fallback past MAX_ROWS rows), forced here."""
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5, coupled_row=True)
    monkeypatch.setattr(ftbu, "prioritized", lambda *args: None)
    _check(exact.coverage(case, x0, U, 0.9, 12))


def test_coverage_prioritized_singular() -> None:
    """A redundant coupled row per step makes the row covariance singular: rows past the rank are exact
    checks on bounds shrunk by their residual spread."""
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5, coupled_row=True)
    f = ftbu.prioritized(ftbu.cached_precompute(case.problem())[0], x0, U)
    assert f is not None and f.rank == 30 < f.rows
    _check(exact.coverage(case, x0, U, 0.9, 40))


def test_coverage_noise_free_coordinate() -> None:
    """A coordinate without noise: its rows have no variance at all and are checked exactly."""
    case, x0, U = exact.noise_free_case()
    truth = case.truth(x0, U)
    assert 0.05 < truth < 0.95 and case.coordinate(2, x0, U) == 1.0
    f = ftbu.prioritized(ftbu.cached_precompute(case.problem())[0], x0, U)
    assert f is not None and f.rank == 20 < f.rows
    _check(exact.coverage(case, x0, U, 0.9, 40))


def test_boole_never_exceeds_truth() -> None:
    case, x0, U = exact.gaussian_case(10, (0.05, 0.1), 0.5)
    for plan in (U, None):
        c = exact.coverage(case, x0, plan, 0.9, 3, "chance")
        assert c.violations == 0 and c.sources == {"boole"}


def test_coverage_sampled_laplace() -> None:
    case, x0, U = exact.scalar_case(NOISES["laplace"], a=0.9)
    _check(exact.coverage(case, x0, U, 0.9, 40, options={"tolerance": 1e-2}))


# --- the margin is the documented one (a halved or missing margin fails here) ------------------------------

@pytest.mark.parametrize("coupled", [False, True])
def test_rqmc_margin_is_t_times_se_plus_unseen_share(coupled: bool) -> None:
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5, coupled_row=coupled)
    for conf in (0.9, 0.99):
        o = Options(seed=3, confidence=conf)
        r = solve(case.problem(), x0, "ftbu", o, input_sequence=U).results[0]
        assert r.bound_source == "sampled"
        lower, est, se, n = _numbers(r)
        t = stats.t.ppf(conf, o.randomizations - 1)
        unseen = np.log(1.0 / (1.0 - conf)) / n     # the share of the estimate no point can vouch for
        assert 0.0 < lower <= est * (1.0 - unseen) - t * se


def test_clopper_pearson_margin() -> None:
    case, x0, U = exact.scalar_case(NOISES["uniform"])
    for conf in (0.9, 0.99):
        r = solve(case.problem(), x0, "ftbu", Options(seed=1, confidence=conf, tolerance=1e-2),
                  input_sequence=U).results[0]
        lower, est, _, n = _numbers(r)
        hits = round(est * n)
        assert 0.0 < lower <= stats.beta.ppf(1.0 - conf, hits, n - hits + 1) + 1e-15


# --- certification points are not the optimizer's ----------------------------------------------------------

def test_rqmc_certificate_uses_points_the_optimizer_never_saw(monkeypatch: pytest.MonkeyPatch) -> None:
    """Spies on the point sets handed out and on the estimates computed: the returned estimate
    must come from a point set that is neither the optimizer's nor a prefix-sharing twin of it."""
    handed: list[tuple[int, np.ndarray]] = []
    estimates: list[tuple[float, np.ndarray]] = []
    get = ftbu.Points.get

    def spy_get(self: ftbu.Points, dim: int, stream: int, per: int) -> ftbu.PointSet:
        ps = get(self, dim, stream, per)
        handed.append((stream, ps.points))
        return ps
    real = ftbu.estimate_points

    def spy_estimate(f: ftbu.Integrand, points: ftbu.Points, stream: int, size: int, *args: Any,
                     **kwargs: Any) -> ftbu.Estimate | None:
        e = real(f, points, stream, size, *args, **kwargs)
        if e is not None:
            estimates.append((e.value, points.get(f.dims, stream, size).points))
        return e
    monkeypatch.setattr(ftbu.Points, "get", spy_get)
    monkeypatch.setattr(ftbu, "estimate_points", spy_estimate)
    case, x0, _ = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    r = solve(case.problem(), x0, "ftbu", Options(seed=11, confidence=0.9)).results[0]
    assert r.bound_source == "sampled" and (r.iterations or 0) > 0
    optimizer = [p for s, p in handed if s == ftbu._OPT_STREAM]
    assert optimizer, "the optimizer's point set was not drawn through the point cache"
    used = [p for v, p in estimates if v == r.estimate]
    assert len(used) == 1
    final = used[0]
    for opt in optimizer:
        assert not np.shares_memory(final, opt)
        k = min(len(opt), len(final))
        assert not np.any(np.all(np.isclose(final[:k, None, :min(opt.shape[1], final.shape[1])],
                                            opt[None, :k, :min(opt.shape[1], final.shape[1])]), axis=-1))


def test_sampled_certificate_uses_fresh_trajectories(monkeypatch: pytest.MonkeyPatch) -> None:
    """The hits behind the returned estimate come from trajectories that share no row with the optimizer's."""
    calls: list[tuple[np.ndarray, int]] = []
    real = sampled.hit_count

    def spy(rows: sampled._Rows, noise: np.ndarray, x0: np.ndarray, U: np.ndarray) -> int:
        k = real(rows, noise, x0, U)
        calls.append((noise, k))
        return k
    monkeypatch.setattr(sampled, "hit_count", spy)
    case, x0, _ = exact.scalar_case(NOISES["laplace"], a=0.9)
    problem = case.problem()
    r = solve(problem, x0, "ftbu", Options(seed=4, confidence=0.9, tolerance=1e-2)).results[0]
    draws, _ = sampled._draws(problem, Options(seed=4))
    opt_rows = {row.tobytes() for row in draws.noise}
    fresh = [(noise, k) for noise, k in calls if not np.shares_memory(noise, draws.noise)]
    _, est, _, n = _numbers(r)
    cert = fresh[-int(np.ceil(n / sampled.CHUNK)):]
    assert sum(len(noise) for noise, _ in cert) == n
    assert sum(k for _, k in cert) == round(est * n)
    assert not any(row.tobytes() in opt_rows for noise, _ in cert for row in noise)


# --- sizing: meets the tolerance, never overflows ----------------------------------------------------------

def test_margin_meets_the_tolerance() -> None:
    """The final set is sized for t * se + the unseen share <= tolerance (no time limit in the way)."""
    case, x0, U = exact.gaussian_case(3, (0.1, 0.15), 0.5)
    for tol in (1e-3, 1e-4):
        r = solve(case.problem(), x0, "ftbu", Options(seed=2, confidence=0.99, tolerance=tol),
                  input_sequence=U).results[0]
        lower, est, _, _ = _numbers(r)
        assert r.status == "checked" and r.bound_source == "sampled"
        assert est - lower <= tol


@pytest.mark.parametrize("tolerance", [1e-160, 1e-300])
def test_tiny_tolerance_runs_to_the_time_limit_without_overflow(tolerance: float) -> None:
    case, x0, U = exact.gaussian_case(2, (0.1, 0.15), 0.5)
    """The front door refuses such a tolerance (below 1e-5); the solvers behind it must still not overflow."""
    o = Options(seed=1, confidence=0.999999, tolerance=tolerance, time_limit_s=0.5, max_points=1 << 12)
    with pytest.raises(InvalidProblem, match="options.tolerance"):
        solve(case.problem(), x0, "ftbu", o)
    for plan in (U, None):
        lower, est, _, _ = _numbers(ftbu.solve_open_loop(case.problem(), x0[None], o, plan)[0][0])
        assert 0.0 <= lower <= est
    s_case, s_x0, s_U = exact.scalar_case(NOISES["laplace"], a=0.9)
    r = sampled.solve_sampled(s_case.problem(), np.atleast_2d(s_x0), o, s_U)[0][0]
    lower, est, _, _ = _numbers(r)
    assert r.status == "time_limit" and 0.0 <= lower <= est


def test_a_dependent_row_that_binds_is_checked_exactly() -> None:
    """x = (p, q), noise on p only: the row p + q depends on the same noise as p (a singular covariance) and
    cuts the interval of p.  Prioritized, p's row is drawn and p + q's is a check; the truth is one interval."""
    system = System(np.eye(2), np.zeros((2, 1)), Gaussian(np.zeros(2), np.diag([0.09, 0.0])))
    H = np.array([[1.0, 0.0], [-1.0, 0.0], [1.0, 1.0], [-1.0, -1.0], [0.0, 1.0], [0.0, -1.0]])
    target = Polytope(H, np.array([0.2, 1.0, 0.5, 0.5, 1.0, 1.0]))
    problem = Problem(system, 1, Box([-1.0], [1.0]), (target,))
    x0, U = np.array([0.0, 0.1]), np.zeros((1, 1))
    lo, hi = max(-1.0, -0.5 - 0.1), min(0.2, 0.5 - 0.1)        # p in [-1, 0.2] and p + 0.1 in [-0.5, 0.5]
    truth = float(stats.norm.cdf(hi / 0.3) - stats.norm.cdf(lo / 0.3))
    f = ftbu.prioritized(ftbu.cached_precompute(problem)[0], x0, U)
    assert f is not None and f.rank == 1 < f.rows
    r = solve(problem, x0, "ftbu", Options(seed=0), input_sequence=U).results[0]
    lower, est, _, _ = _numbers(r)
    # one variable: scrambled Sobol counts the check's share to about a point (se can be 0; the unseen
    # share covers that); without the check the estimate would be P(p in [-1, 0.2]) ~ 0.747
    assert abs(est - truth) < 1e-3 and lower <= truth


def test_a_noise_free_row_that_fails_makes_the_bound_zero() -> None:
    """Full input on the noise-free coordinate drives its one trajectory out of its safe interval: probability 0
    (the other coordinates alone have probability ~0.4)."""
    case, x0, U = exact.noise_free_case()
    U = U.copy()
    U[:, 2] = 1.0
    assert case.coordinate(2, x0, U) == 0.0 < case.coordinate(0, x0, U) * case.coordinate(1, x0, U)
    r = solve(case.problem(), x0, "ftbu", Options(seed=0), input_sequence=U).results[0]
    assert r.lower_bound == 0.0 and r.estimate == 0.0
