"""The Gaussian estimator: r(x0, U) by Genz's separation of variables in time order.

For a point u in [0,1)^D (D = N r) the algorithm simulates the dynamics,
drawing each whitened disturbance coordinate from its normal distribution
*truncated* to the interval that keeps the current step's constraints
satisfied, and multiplies the truncated masses into a weight.  The mean weight
over a randomized quasi-Monte Carlo point set is an unbiased estimate of
r(x0, U); independent randomizations give its standard error.

With a fixed point set the weight is a smooth function of U, and
:func:`genz` also returns the exact gradient of log(mean weight) by forward
differentiation through the recursion, which the optimizer uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri
from scipy.stats import qmc
from scipy.stats import t as student_t

from .precompute import Precomputed

__all__ = ["PointSet", "point_set", "genz", "Estimate", "estimate", "t_quantile"]

_U_EPS = 1e-15
_SQRT_2PI = np.sqrt(2.0 * np.pi)


@dataclass(frozen=True)
class PointSet:
    """``R`` randomizations of a scrambled Sobol set, stacked: shape (R * M, D)."""

    points: np.ndarray
    randomizations: int

    @property
    def size(self) -> int:
        return self.points.shape[0]


def point_set(dim: int, per_randomization: int, randomizations: int, seed: int | np.random.SeedSequence) -> PointSet:
    """Independent scrambled Sobol point sets (``per_randomization`` a power of two)."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    d = max(dim, 1)
    blocks = [qmc.Sobol(d, scramble=True, seed=np.random.default_rng(child)).random(per_randomization)
              for child in ss.spawn(randomizations)]
    pts = np.clip(np.vstack(blocks), _U_EPS, 1.0 - _U_EPS)
    return PointSet(pts, randomizations)


def _pdf(x: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return np.exp(-0.5 * x * x) / _SQRT_2PI


def _truncated(lo: np.ndarray, hi: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass of N(0,1) on [lo, hi] and the u-quantile of its truncation, both tail-stable.

    Returns (mass, z, ok) with ``ok`` false where the interval is empty or its
    mass underflows (there z is a finite placeholder).
    """
    flip = lo > 0.0                       # both ends in the upper tail: work with -x
    a = np.where(flip, -hi, lo)
    b = np.where(flip, -lo, hi)
    uu = np.where(flip, 1.0 - u, u)
    pa, pb = ndtr(a), ndtr(b)
    mass = pb - pa
    ok = mass > 0.0
    v = pa + uu * mass
    with np.errstate(invalid="ignore", divide="ignore"):
        z = ndtri(v)
    z = np.clip(z, a, b)
    z = np.where(flip, -z, z)
    z = np.where(ok & np.isfinite(z), z, 0.0)
    return np.where(ok, mass, 0.0), z, ok


def genz(pre: Precomputed, x0: np.ndarray, U: np.ndarray, points: np.ndarray,
         gradient: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """Genz weights for every point (shape (M,)) and, optionally, d log w / dU (shape (N*m, M)).

    ``U`` is N x m; the gradient is with respect to U flattened row-major.
    """
    M = points.shape[0]
    n, m = pre.n, pre.m
    P = pre.N * m
    x = np.repeat(np.asarray(x0, float)[:, None], M, axis=1)     # n x M
    logw = np.zeros(M)
    alive = np.ones(M, dtype=bool)
    dlogw = np.zeros((P, M)) if gradient else None
    dx = np.zeros((P, n, M)) if gradient else None
    col = 0
    for k, st in enumerate(pre.steps):
        p_act = (k + 1) * m                         # u_0..u_k influence x_{k+1}
        mean = st.A @ x + (st.B @ U[k] + st.c)[:, None]
        C = st.intervals.C
        beta = C @ mean                             # q x M
        if gradient:
            dmean = st.A @ dx[:p_act]               # (p_act, n, M)
            dmean[k * m:p_act] += st.B.T[:, :, None]
            dbeta = np.einsum("qn,pnM->pqM", C, dmean)
        lo = st.intervals.lo[:, None] - beta
        hi = st.intervals.hi[:, None] - beta
        if st.fixed_rows.size:
            fr = st.fixed_rows
            alive &= np.all((lo[fr] <= 0.0) & (hi[fr] >= 0.0), axis=0)
        zw = np.empty((st.r, M))
        dzw = np.zeros((p_act, st.r, M)) if gradient else None
        vars_by_j = {v.j: v for v in st.variables}
        for j in range(st.r):
            u = points[:, col + j]
            v = vars_by_j.get(j)
            if v is None:                            # unconstrained coordinate
                zw[j] = ndtri(u)
                continue
            s = v.prev @ zw[:j] if j else 0.0        # rows x M
            t = v.pivot[:, None]
            e_lo = (lo[v.rows] - s) / t
            e_hi = (hi[v.rows] - s) / t
            pos = t > 0
            lower_c = np.where(pos, e_lo, e_hi)
            upper_c = np.where(pos, e_hi, e_lo)
            il = np.argmax(lower_c, axis=0)
            iu = np.argmin(upper_c, axis=0)
            idx = np.arange(M)
            a = lower_c[il, idx]
            b = upper_c[iu, idx]
            mass, z, ok = _truncated(a, b, u)
            alive &= ok
            with np.errstate(divide="ignore"):
                logw += np.log(np.where(ok, mass, 1.0))
            zw[j] = z
            if gradient:
                # d(row expression)/dU = -(dbeta + ds) / pivot, for the active row
                ds = np.einsum("rj,pjM->prM", v.prev, dzw[:, :j]) if j else 0.0
                drow = -(dbeta[:, v.rows] + ds) / t[None]
                da = drow[:, il, idx]
                db = drow[:, iu, idx]
                fa = np.where(np.isfinite(a), _pdf(a), 0.0)
                fb = np.where(np.isfinite(b), _pdf(b), 0.0)
                safe_mass = np.where(ok, mass, 1.0)
                dlogw[:p_act] += np.where(ok, (fb * db - fa * da) / safe_mass, 0.0)
                fz = _pdf(z)
                wa = fa * (1.0 - u)
                wb = fb * u
                dz = (wa * da + wb * db) / np.where(fz > 0, fz, 1.0)
                dzw[:, j] = np.where(ok & (fz > 0), dz, 0.0)
        col += st.r
        x = mean + st.GQ @ zw
        if gradient:
            dx[:p_act] = dmean + np.einsum("nr,prM->pnM", st.GQ, dzw)
    w = np.where(alive, np.exp(logw), 0.0)
    if gradient:
        dlogw = np.where(alive, dlogw, 0.0)
    return w, dlogw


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
