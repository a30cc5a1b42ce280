"""worker.engine.estimators.normal: the vectorizable normal functions against 40-digit mpmath, their
tables against a fresh fit, and the vector weights kernel against the scalar one (scipy's
special functions, one sample at a time)."""

from __future__ import annotations

from pathlib import Path

import mpmath
import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worker.engine.estimators import normal
from worker.engine.estimators.dense import _weights, factor_rows, weights_grad_kernel, weights_grad_sum
from worker.engine.estimators.gaussian import point_set
from worker.engine.estimators.normal_fit import QMIN, fit
from worker.engine.solvers.ftbu import ROUNDING

EPS = float(np.finfo(float).eps)
mpmath.mp.dps = 40


def _each(fn):  # type: ignore[no-untyped-def]
    """A compiled loop applying ``fn`` to every element (the way the kernel calls it)."""
    @numba.njit(fastmath=normal.VECTOR_MATH, error_model="numpy")
    def apply(xs: np.ndarray, out: np.ndarray) -> None:
        for i in range(xs.size):
            out[i] = fn(xs[i])

    def run(xs: np.ndarray) -> np.ndarray:
        out = np.empty_like(xs)
        apply(np.ascontiguousarray(xs, dtype=float), out)
        return out
    return run


_tail, _quantile, _exp, _log = (_each(f) for f in (normal.lower_tail, normal.lower_quantile, normal.exp_neg,
                                                   normal.log_pos))


@numba.njit(fastmath=normal.VECTOR_MATH, error_model="numpy")
def _block(a: np.ndarray, b: np.ndarray, u: np.ndarray, draw: bool) -> tuple[np.ndarray, np.ndarray]:
    work = np.empty((6, a.size))
    work[0], work[1], work[2] = a, b, u
    normal.truncated_block(work, a.size, draw)
    return work[3].copy(), work[2].copy()


def _mp_quantile(q: float) -> mpmath.mpf:
    z = mpmath.mpf(-mpmath.sqrt(-2 * mpmath.log(q)))
    for _ in range(100):
        step = (mpmath.ncdf(z) - q) / mpmath.npdf(z)
        z -= step
        if abs(step) < mpmath.mpf(10) ** -35:
            break
    return z


def test_the_tables_are_the_fit() -> None:
    committed = (Path(normal.__file__).parent / "normal_tables.py").read_text()
    assert fit() == committed


def test_lower_tail_is_within_4_eps_relative() -> None:
    ys = np.r_[np.linspace(0.0, 8.5, 1201), np.linspace(8.5, 37.5, 600),
               np.random.default_rng(0).uniform(0.0, 37.5, 400)]
    got = _tail(ys)
    truth = np.array([float(mpmath.ncdf(-mpmath.mpf(y))) for y in ys])
    assert np.all(np.abs(got - truth) <= 4 * EPS * truth)
    assert list(_tail(np.array([38.5, 40.0, 1e10, np.inf]))) == [0.0] * 4    # below the normal numbers
    # the gap that is left between 37.5 and 38.5 is under 1e-300 in absolute terms
    assert np.all(_tail(np.linspace(37.5, 38.5, 101)) <= 1e-300)


def test_lower_quantile_is_within_4_eps_of_max_1_z() -> None:
    qs = np.r_[np.logspace(-300, np.log10(0.5), 1500), np.linspace(0.2, 0.5, 300),
               np.random.default_rng(1).uniform(0.0, 0.5, 300)]
    qs = qs[qs >= QMIN]
    got = _quantile(qs)
    truth = np.array([float(_mp_quantile(mpmath.mpf(q))) for q in qs])
    assert np.all(np.abs(got - truth) <= 4 * EPS * np.maximum(1.0, np.abs(truth)))
    assert np.all(_quantile(np.array([1e-310, 1e-320, 5e-324])) == _quantile(np.array([QMIN]))[0])


def test_exp_and_log_are_within_an_ulp_or_two() -> None:
    v = np.r_[np.linspace(-708.0, 0.0, 4001), -np.logspace(-300, 2, 200)]
    assert np.all(np.abs(_exp(v) - np.exp(v)) <= 2 * EPS * np.exp(v))
    assert np.all(_exp(np.array([-708.5, -1e5, -np.inf])) == 0.0)
    x = np.logspace(-307, 307, 4001)
    assert np.all(np.abs(_log(x) - np.log(x)) <= 2 * EPS * np.maximum(1.0, np.abs(np.log(x))))


_END = st.floats(-40.0, 40.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(_END, _END, st.floats(1e-15, 1 - 1e-15), st.sampled_from([-np.inf, np.inf, None]))
def test_truncated_mass_and_draw(a: float, b: float, u: float, infinite: float | None) -> None:
    """Each mass within 4 eps (absolute: the certificate's rounding allowance per factor) and within
    4 eps of the two lower-tail values it is the difference of (so deep tails keep their relative
    precision); the draw lies in [a, b] and Phi(z) is where u puts it, as finely as doubles near
    Phi(z) resolve."""
    if infinite is not None:
        a, b = (infinite, b) if infinite < 0 else (a, infinite)
    a, b = min(a, b), max(a, b)
    mass, z = (float(v[0]) for v in _block(np.array([a]), np.array([b]), np.array([u]), True))
    A, B = mpmath.mpf(a), mpmath.mpf(b)
    lo, hi = (-B, -A) if a > 0 else (A, B)           # the same mass, lo <= 0 (no digits lost to 1 - Phi)
    exact = mpmath.ncdf(hi) - mpmath.ncdf(lo)
    assert abs(mass - exact) <= ROUNDING
    tails = mpmath.ncdf(lo) + mpmath.ncdf(-abs(hi))
    assert abs(mass - exact) <= 4 * EPS * tails + EPS * exact + 1e-300
    if exact > 1e-290:
        assert a <= z <= b
        Z = mpmath.mpf(-z if a > 0 else z)           # the draw in the same frame
        share = mpmath.ncdf(Z) - mpmath.ncdf(lo)
        # u * mass is added to a CDF value: the draw is as fine as the double next to Phi(Z)
        assert abs(share - (1 - u if a > 0 else u) * exact) <= 1e-9 * exact + 8 * EPS * min(mpmath.ncdf(Z),
                                                                                        mpmath.ncdf(-Z))
    assert ROUNDING >= 4 * EPS


def _random_factor(seed: int):  # type: ignore[no-untyped-def]
    """Random correlated rows, some loose, some one-sided, some singular (exact checks)."""
    rng = np.random.default_rng(seed)
    R, r = 14, 11
    F = rng.normal(size=(R, r))
    mid = rng.normal(0.0, 2.0, R)
    half = rng.choice([0.3, 1.0, 3.0, 40.0], R)
    lo, hi = mid - half, mid + half
    lo[rng.random(R) < 0.3] = -np.inf
    return factor_rows(F @ F.T, lo, hi, np.zeros(1)), rng


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vector_weights_match_the_scalar_kernel(seed: int) -> None:
    """The vector kernels' weights equal the scalar kernel's (which calls scipy's functions) to 1e-13, and
    the optimizer's gradient sum equals the sum of its per-sample gradients, on blocks not multiples of 64."""
    f, rng = _random_factor(seed)
    ps = point_set(f.dims, 300, 3, seed)
    G = rng.normal(0.0, 0.5, (f.rows, 4))
    ref, dlogw = weights_grad_kernel(f.L, f.lo, f.hi, f.rank, G, ps.points)
    assert f.rank < f.rows and np.mean(ref > 0) > 0.2
    assert np.max(np.abs(_weights(f.L, f.lo, f.hi, f.rank, ps.points, ps.normals) - ref)) <= 1e-13
    w, total = weights_grad_sum(f.L, f.lo, f.hi, f.rank, G, ps.points, ps.normals)
    assert np.max(np.abs(w - ref)) <= 1e-13
    expected = (ref[:, None] * dlogw).sum(axis=0)
    assert np.allclose(total, expected, rtol=1e-10, atol=1e-12)


def test_a_set_split_over_a_borrowed_core_gives_the_same_weights() -> None:
    from worker.engine.estimators.dense import weights
    from worker.engine.support import cores

    f, _ = _random_factor(4)
    ps = point_set(f.dims, 2048, 3, 4)
    try:
        alone = weights(f, ps.points, ps.normals)
        cores.lend(lambda: 1)
        split = weights(f, ps.points, ps.normals)
    finally:
        cores.lend(lambda: 0)
    assert np.array_equal(alone, split)
