"""The prioritized estimator's exact checks (rows past the noise rank) stay on the safe side.

Two rows that are almost the same combination of the noise: y1 = z1, y2 = z1 + eps z2, with eps
so small that y2's residual variance after y1 falls below the rank cut, so y2 becomes an exact
check.  Both rows ask <= 0; the truth is the bivariate normal orthant 1/4 + asin(rho)/(2 pi)
(rho = 1/sqrt(1 + eps^2)), just below 1/2.  Checking y2 on its unshrunk interval passes every
point (z1 <= 0 is drawn already), an estimate of exactly 1/2: above the truth.  Shrinking the
interval by 9 residual standard deviations keeps the estimate below it.
"""

from __future__ import annotations

import numpy as np

from worker.engine.estimators.dense import estimate_dense, factor_rows
from worker.engine.estimators.gaussian import point_set

EPS = 1.3e-5      # residual variance eps^2 / (1 + eps^2) ~ 1.7e-10: under the cut, a check, not a variable


def test_a_nearly_dependent_row_is_checked_on_a_shrunk_interval() -> None:
    cov = np.array([[1.0, 1.0], [1.0, 1.0 + EPS ** 2]])
    factor = factor_rows(cov, np.full(2, -np.inf), np.zeros(2), np.zeros(0))
    assert factor.rank == 1 and factor.rows == 2
    rho = 1.0 / np.sqrt(1.0 + EPS ** 2)
    truth = 0.25 + np.arcsin(rho) / (2.0 * np.pi)
    est = estimate_dense(factor, point_set(factor.dims, 1 << 16, 8, seed=3))
    assert 0.5 - truth > 1e-6                          # the gap an unshrunk check would overstate by
    assert est.value < truth, (est.value, truth)
    assert est.value > truth - 1e-3                    # shrunk, not discarded


def test_a_row_with_its_own_noise_is_not_checked() -> None:
    """The same rows with eps well above the cut: two variables, an estimate at the truth."""
    eps = 1e-2
    cov = np.array([[1.0, 1.0], [1.0, 1.0 + eps ** 2]])
    factor = factor_rows(cov, np.full(2, -np.inf), np.zeros(2), np.zeros(0))
    assert factor.rank == 2
    truth = 0.25 + np.arcsin(1.0 / np.sqrt(1.0 + eps ** 2)) / (2.0 * np.pi)
    est = estimate_dense(factor, point_set(factor.dims, 1 << 12, 8, seed=3))
    assert abs(est.value - truth) <= 4.0 * est.std_error + 1e-9
