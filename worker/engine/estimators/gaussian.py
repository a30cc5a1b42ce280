"""The Gaussian estimator: r(x0, U) by Genz's separation of variables in time order.

For a point u in [0,1)^D (D = N r) the algorithm simulates the dynamics,
drawing each whitened disturbance coordinate from its normal distribution
*truncated* to the interval that keeps the current step's constraints
satisfied, and multiplies the truncated masses into a weight.  The mean weight
over a randomized quasi-Monte Carlo point set is an unbiased estimate of
r(x0, U); independent randomizations give its standard error.

With a fixed point set the weight is a smooth function of U, and
:func:`genz` also returns the exact gradient of log(mean weight) by forward
differentiation through the recursion: the optimizer's surrogate where the
prioritized estimator of :mod:`worker.engine.estimators.dense` does not apply.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri
from scipy.stats import t as student_t

from ..support import stop
from ..support.precompute import Precomputed
from .kernel import packed, run
from .sobol import scrambled_sobol

__all__ = ["PointSet", "point_set", "genz", "Estimate", "estimate", "t_quantile"]

_U_EPS = 1e-15


@dataclass(frozen=True)
class PointSet:
    """``R`` randomizations of a scrambled Sobol set, stacked: shape (R * M, D), and the points'
    standard normal quantiles (the untruncated draws, computed once instead of per use)."""

    points: np.ndarray
    randomizations: int
    normals: np.ndarray

    @property
    def size(self) -> int:
        return self.points.shape[0]

    @property
    def nbytes(self) -> int:
        return self.points.nbytes + self.normals.nbytes


def point_set(dim: int, per_randomization: int, randomizations: int, seed: int | np.random.SeedSequence) -> PointSet:
    """Independent scrambled Sobol point sets of ``per_randomization`` points each (:mod:`.sobol`).

    A size that is not a power of two takes the first points of the next power of two: every
    scrambled point is still uniform on the cube (the estimate stays unbiased and the randomizations
    independent), only the balance of the full set is given up.  The task's stop is checked between
    randomizations (:class:`~worker.engine.model.problem.TimeLimitExceeded` when it passed).
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    d = max(dim, 1)
    pts = np.empty((randomizations * per_randomization, d))    # filled in place: no stacked copies
    for i, child in enumerate(ss.spawn(randomizations)):
        if stop.past():
            raise stop.stopped(f"the point sets ({randomizations} x {per_randomization} points in {d} dimensions) "
                               "were not drawn within the time limit")
        block = pts[i * per_randomization:(i + 1) * per_randomization]
        scrambled_sobol(block, np.random.default_rng(child))
        np.clip(block, _U_EPS, 1.0 - _U_EPS, out=block)
    return PointSet(pts, randomizations, ndtri(pts))


def genz(pre: Precomputed, x0: np.ndarray, U: np.ndarray, points: np.ndarray,
         gradient: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Genz weights for every point (shape (M,)) and, optionally, d log w / dU (shape (N*m, M)).

    ``U`` is N x m; the gradient is with respect to U flattened row-major.  The
    recursion itself is the compiled loop of :mod:`worker.engine.estimators.kernel`.
    """
    assert pre.x0_cov is None, "the time-ordered recursion starts from a point x0 (beliefs take the stacked rows)"
    return run(packed(pre), x0, U, points, gradient)


@dataclass(frozen=True)
class Estimate:
    value: float
    std_error: float
    samples: int


def t_quantile(confidence: float, randomizations: int) -> float:
    """One-sided Student-t quantile with R - 1 degrees of freedom."""
    return float(student_t.ppf(confidence, randomizations - 1))


def estimate(pre: Precomputed, x0: np.ndarray, U: np.ndarray, ps: PointSet) -> Estimate:
    """RQMC estimate of r(x0, U) and its standard error over the randomizations."""
    w, _ = genz(pre, x0, U, ps.points)
    means = w.reshape(ps.randomizations, -1).mean(axis=1)
    se = float(means.std(ddof=1) / np.sqrt(ps.randomizations)) if ps.randomizations > 1 else float("inf")
    return Estimate(float(means.mean()), se, ps.size)
