"""worker.engine.estimators.kernel: the compiled normal functions against scipy, the weights of a one-variable
problem against the exact mass, and the compiled forward-mode gradient against finite differences."""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr, ndtri

from worker.engine.estimators.gaussian import point_set
from worker.engine.estimators.kernel import ndtr as fast_ndtr
from worker.engine.estimators.kernel import ndtri as fast_ndtri
from worker.engine.estimators.kernel import packed, run
from worker.engine.estimators.kernel import pdf as fast_pdf
from worker.engine.model.disturbances import Gaussian
from worker.engine.model.problem import Problem, System
from worker.engine.model.reference import X1, double_integrator
from worker.engine.model.sets import Box
from worker.engine.support.precompute import precompute


def test_compiled_normal_functions_match_scipy() -> None:
    for x in np.linspace(-12.0, 12.0, 97):
        assert abs(fast_ndtr(x) - ndtr(x)) <= 1e-14 + 1e-12 * ndtr(x)
        assert abs(fast_pdf(x) - np.exp(-0.5 * x * x) / np.sqrt(2 * np.pi)) <= 1e-15
    qs = [1e-300, 1e-12, 1e-6, 0.01, 0.3, 0.5, 0.77, 0.999, 1 - 1e-12]
    for q in qs:        # scipy's own ndtri called from compiled code: the binding passes its argument through
        assert fast_ndtri(q) == ndtri(q)
        assert abs(fast_ndtr(fast_ndtri(q)) - q) <= 1e-14 * q + 1e-300             # and it inverts the compiled CDF
    assert fast_ndtri(0.0) == -np.inf and fast_ndtri(1.0) == np.inf


def test_one_step_weights_are_the_exact_interval_mass() -> None:
    # x_1 = x0 + u + w, w ~ N(0, 0.04), K_1 = [-1, 0.5]: every sample's weight is the mass itself
    problem = Problem(System([[1.0]], [[1.0]], Gaussian([0.0], [[0.04]])), 1, Box([-1.0], [1.0]),
                      (Box([-1.0], [0.5]),))
    pre = precompute(problem)
    pts = point_set(pre.dim, 64, 2, 0).points
    for x0, u in ((0.0, 0.0), (0.3, -0.1), (-0.9, 0.4)):
        w, g = run(packed(pre), np.array([x0]), np.array([[u]]), pts, True)
        m = x0 + u
        mass = ndtr((0.5 - m) / 0.2) - ndtr((-1.0 - m) / 0.2)
        assert np.allclose(w, mass, rtol=1e-12)
        dlog = (np.exp(-0.5 * ((-1.0 - m) / 0.2) ** 2) - np.exp(-0.5 * ((0.5 - m) / 0.2) ** 2)) / (
            0.2 * np.sqrt(2 * np.pi) * mass)
        assert g is not None and np.allclose(g, dlog, rtol=1e-9)


def test_gradient_matches_central_differences_on_the_double_integrator() -> None:
    di = double_integrator()
    pre = precompute(di)
    pts = point_set(pre.dim, 16, 2, 3).points
    U = np.r_[-np.ones(8), -0.5, 0.7][:, None] * 0.9
    w, g = run(packed(pre), X1, U, pts, True)
    assert g is not None and np.all(w > 0)
    h = 1e-6
    for j in range(U.size):
        e = np.zeros(U.size)
        e[j] = h
        up = run(packed(pre), X1, U + e.reshape(U.shape), pts, False)[0]
        down = run(packed(pre), X1, U - e.reshape(U.shape), pts, False)[0]
        fd = (np.log(up) - np.log(down)) / (2 * h)
        assert np.allclose(g[j], fd, rtol=1e-4, atol=1e-6), j


def test_a_loose_interval_draws_untruncated_within_the_rounding_allowance() -> None:
    """Past LOOSE on both sides the mass is taken as 1: the mass left out (scipy) is under the 4 eps
    the certificate allows per factor, and the draw is the plain inverse CDF; closer, the exact path."""
    from worker.engine.estimators.kernel import LOOSE, truncated_draw
    from worker.engine.solvers.ftbu import ROUNDING

    assert 2.0 * ndtr(-LOOSE) <= ROUNDING
    for u in (1e-9, 0.3, 0.5, 0.97):
        z, mass = truncated_draw(-LOOSE - 1e-9, LOOSE + 1e-9, u)
        assert mass == 1.0 and z == ndtri(u)
        z, mass = truncated_draw(-3.0, LOOSE + 1.0, u)
        assert abs(mass - (ndtr(LOOSE + 1.0) - ndtr(-3.0))) < 1e-15
        assert abs(ndtr(z) - (ndtr(-3.0) + u * mass)) < 1e-12
