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

import time
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtri, stdtrit

from ..support import stop
from ..support.precompute import Precomputed
from .kernel import packed, run
from .sobol import Sobol, scrambled_sobol

__all__ = ["DRAW_COST", "Draws", "PointSet", "point_set", "genz", "Estimate", "estimate", "t_quantile"]

_U_EPS = 1e-15


@dataclass(frozen=True)
class PointSet:
    """``R`` randomizations of a scrambled Sobol set, interleaved point by point: row ``i * R + r`` of
    ``points`` (shape (M * R, D)) is point i of randomization r, so the first m points of every
    randomization are the first m * R rows (:meth:`prefix`, a view); and the points' standard normal
    quantiles (the untruncated draws, computed once instead of per use)."""

    points: np.ndarray
    randomizations: int
    normals: np.ndarray

    @property
    def size(self) -> int:
        return self.points.shape[0]

    @property
    def per_randomization(self) -> int:
        return self.size // self.randomizations

    @property
    def nbytes(self) -> int:
        return self.points.nbytes + self.normals.nbytes

    def prefix(self, per_randomization: int) -> PointSet:
        """The first ``per_randomization`` points of every randomization (a set of that size)."""
        rows = per_randomization * self.randomizations
        return PointSet(self.points[:rows], self.randomizations, self.normals[:rows])

    def means(self, w: np.ndarray) -> np.ndarray:
        """The per-randomization means of weights ``w`` (one a row)."""
        return w.reshape(-1, self.randomizations).mean(axis=0)


def point_set(dim: int, per_randomization: int, randomizations: int, seed: int | np.random.SeedSequence) -> PointSet:
    """Independent scrambled Sobol point sets of ``per_randomization`` points each (:mod:`.sobol`), interleaved.

    A size that is not a power of two takes the first points of the next power of two: every
    scrambled point is still uniform on the cube (the estimate stays unbiased and the randomizations
    independent), only the balance of the full set is given up.  The task's stop is checked between
    randomizations (:class:`~worker.engine.model.problem.TimeLimitExceeded` when it passed); each
    randomization's normal quantiles are computed with it.
    """
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    d = max(dim, 1)
    pts = np.empty((per_randomization, randomizations, d))    # filled in place: no stacked copies
    normals = np.empty_like(pts)
    block = np.empty((per_randomization, d))
    for r, child in enumerate(ss.spawn(randomizations)):
        if stop.past():
            raise stop.stopped(f"the point sets ({randomizations} x {per_randomization} points in {d} dimensions) "
                               "were not drawn within the time limit")
        scrambled_sobol(block, np.random.default_rng(child))
        np.clip(block, _U_EPS, 1.0 - _U_EPS, out=pts[:, r])
        ndtri(pts[:, r], out=normals[:, r])
    return PointSet(pts.reshape(-1, d), randomizations, normals.reshape(-1, d))


class Draws:
    """The points of ``point_set(dim, per_randomization, randomizations, seed)``, drawn piece by piece:
    :meth:`next` continues every randomization where its last piece ended.

    For point sets too large to draw at once (the final certificate of a large problem): the work
    between two looks at the task's stop is one piece.  :data:`DRAW_COST` learns what a point costs.
    """

    def __init__(self, dim: int, per_randomization: int, randomizations: int, seed: np.random.SeedSequence,
                 normals: bool) -> None:
        self.dim = max(dim, 1)
        self._size = per_randomization
        self._sets = [Sobol(self.dim, per_randomization, np.random.default_rng(child))
                      for child in seed.spawn(randomizations)]
        self._normals = normals

    def next(self, count: int) -> tuple[np.ndarray, np.ndarray | None]:
        """The next ``count`` points of every randomization, interleaved (``count * R`` rows), and (when
        asked for) their normal quantiles."""
        t0 = time.perf_counter()
        R = len(self._sets)
        out = np.empty((count, R, self.dim))
        block = np.empty((count, self.dim))
        for r, sobol in enumerate(self._sets):
            sobol.fill(block)
            out[:, r] = block
        flat = out.reshape(-1, self.dim)
        np.clip(flat, _U_EPS, 1.0 - _U_EPS, out=flat)
        normals = ndtri(flat) if self._normals else None
        DRAW_COST.observe(self._normals, (time.perf_counter() - t0) / flat.size)
        return flat, normals


class _DrawCost:
    """Seconds to draw one coordinate of a point (with or without its normal quantile), as measured by
    :class:`Draws` in this process (a tenth of the way to each new measurement)."""

    def __init__(self) -> None:
        self._seconds = {False: 1e-8, True: 4e-8}     # until measured: the idle 2-core machine's figures

    def observe(self, normals: bool, seconds: float) -> None:
        self._seconds[normals] += 0.1 * (seconds - self._seconds[normals])

    def per_point(self, dim: int, normals: bool) -> float:
        return max(dim, 1) * self._seconds[normals]


DRAW_COST = _DrawCost()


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
    """One-sided Student-t quantile with R - 1 degrees of freedom (scipy's ufunc: ``stats.t.ppf`` is the
    same number through 75 us of argument handling, per query)."""
    return float(stdtrit(randomizations - 1, confidence))


def estimate(pre: Precomputed, x0: np.ndarray, U: np.ndarray, ps: PointSet) -> Estimate:
    """RQMC estimate of r(x0, U) and its standard error over the randomizations."""
    w, _ = genz(pre, x0, U, ps.points)
    means = ps.means(w)
    se = float(means.std(ddof=1) / np.sqrt(ps.randomizations)) if ps.randomizations > 1 else float("inf")
    return Estimate(float(means.mean()), se, ps.size)
