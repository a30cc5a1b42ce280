"""Prioritized Genz estimator over the stacked constraint rows (Genz & Bretz variable ordering).

The tube's interval rows stacked over all steps, Y = C X, are Gaussian with a
mean affine in (x0, U) and a covariance that depends on neither.  Genz's
separation of variables works in any order of the rows; taking at each stage
the row with the smallest conditional probability (Genz & Bretz's
prioritization) puts the tight constraints (usually the target at step N)
first, where they are integrated exactly, instead of last as in time order.
Measured on the reference cases this cuts the standard error by 20-700x at the
same number of points, which is why certification uses it; the optimizer keeps
the time-ordered recursion (:mod:`worker.engine.kernel`), whose exact gradients need
a fixed ordering.

The ordering depends on (x0, U), so the permuted Cholesky factor is rebuilt
per certified plan (O(R^3), compiled).  A singular row covariance (more rows
than noise dimensions, or noise-free directions) is left to the time-ordered
estimator, which handles it exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from .gaussian import Estimate, PointSet
from .kernel import FAST, _ndtr, _pdf, truncated_draw
from .precompute import Precomputed

__all__ = ["MAX_ROWS", "Factor", "row_covariance", "factor_rows", "prioritized", "shifted", "weights", "weights_grad",
           "estimate_dense"]

MAX_ROWS = 800          # above this the O(R^3) factorization per plan costs more than it saves
_SINGULAR_TOL = 1e-10




def _build_covariance(pre: Precomputed) -> np.ndarray | None:
    R = pre.rows.lo.size
    if R == 0 or R > MAX_ROWS:
        return None
    # x_{k+1} = mean + sum_{j<=k} A_k...A_{j+1} G_j z_j: the rows of step k see C_k times these blocks
    L = np.zeros((R, pre.dim))
    roots: list[np.ndarray] = []
    start = 0
    for st in pre.steps:
        roots = [st.A @ P for P in roots] + [st.GQ]       # GQ is as good a square root as G
        part = st.intervals.C @ np.hstack(roots)
        L[start:start + part.shape[0], :part.shape[1]] = part
        start += part.shape[0]
    return L @ L.T


def row_covariance(pre: Precomputed) -> np.ndarray | None:
    """Covariance of the stacked rows (built once per precomputation), or None when there are too many rows."""
    return pre.derived("dense.row_covariance", lambda: _build_covariance(pre))


@numba.njit(cache=True, fastmath=FAST)
def _factor(cov: np.ndarray, lo: np.ndarray,
            hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool]:
    """Prioritized, scaled Cholesky: (L with unit diagonal, lo, hi, perm, scale, ok).

    Row k of the result is original row ``perm[k]``, its bounds are the original
    ones times ``scale[k]``; ``ok`` is False for a singular covariance.
    """
    n = cov.shape[0]
    c = cov.copy()
    a = lo.copy()
    b = hi.copy()
    perm = np.arange(n)
    scale = np.ones(n)
    for i in range(n):
        d = math.sqrt(max(cov[i, i], 0.0))
        if d == 0.0:
            return c, a, b, perm, scale, False
        a[i] /= d
        b[i] /= d
        scale[i] = 1.0 / d
    for i in range(n):
        di = math.sqrt(cov[i, i])
        for j in range(n):
            c[i, j] /= di * math.sqrt(cov[j, j])
    y = np.zeros(n)
    for k in range(n):
        best = -1
        best_mass = math.inf
        for i in range(k, n):
            if c[i, i] <= _SINGULAR_TOL * (k + 1):
                continue
            s = 0.0
            for j in range(k):
                s += c[i, j] * y[j]
            ci = math.sqrt(c[i, i])
            la = (a[i] - s) / ci
            lb = (b[i] - s) / ci
            mass = _ndtr(lb) - _ndtr(la) if la <= 0.0 else _ndtr(-la) - _ndtr(-lb)
            if mass < best_mass:
                best_mass = mass
                best = i
        if best < 0:
            return c, a, b, perm, scale, False
        if best != k:          # swap variables k and best: whole rows and columns of the working matrix
            for j in range(n):
                t = c[k, j]
                c[k, j] = c[best, j]
                c[best, j] = t
            for j in range(n):
                t = c[j, k]
                c[j, k] = c[j, best]
                c[j, best] = t
            t = a[k]
            a[k] = a[best]
            a[best] = t
            t = b[k]
            b[k] = b[best]
            b[best] = t
            t = scale[k]
            scale[k] = scale[best]
            scale[best] = t
            ti = perm[k]
            perm[k] = perm[best]
            perm[best] = ti
        ck = math.sqrt(c[k, k])
        s = 0.0
        for j in range(k):
            s += c[k, j] * y[j]
        la = (a[k] - s) / ck
        lb = (b[k] - s) / ck
        for i in range(k + 1, n):
            c[i, k] /= ck
        for i in range(k + 1, n):
            for j in range(k + 1, i + 1):
                c[i, j] -= c[i, k] * c[j, k]
                c[j, i] = c[i, j]
        mass = best_mass
        if mass > 1e-300:
            y[k] = (_pdf(la) - _pdf(lb)) / mass
        elif la > 0.0:
            y[k] = la
        else:
            y[k] = lb
        for j in range(k):
            c[k, j] /= ck
        c[k, k] = 1.0
        for j in range(k + 1, n):
            c[k, j] = 0.0
        a[k] /= ck
        b[k] /= ck
        scale[k] /= ck
    return c, a, b, perm, scale, True


@dataclass(frozen=True)
class Factor:
    """A prioritized factorization for one plan: ``lo <= L y <= hi`` row by row, y ~ N(0, I).

    Row k is stacked row ``perm[k]`` scaled by ``scale[k]``; only the bounds depend
    on the plan, so the same factor (same ordering) serves nearby plans too.
    """

    L: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    perm: np.ndarray
    scale: np.ndarray
    U: np.ndarray          # the plan the bounds are for (N*m, flattened)

    @property
    def rows(self) -> int:
        return self.L.shape[0]


def prioritized(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> Factor | None:
    """The prioritized factorization for the plan, or None (use the time-ordered estimator)."""
    cov = row_covariance(pre)
    if cov is None:
        return None
    r = pre.rows
    Uf = np.asarray(U, float).ravel()
    mean = r.x0_map @ np.asarray(x0, float) + r.U_map @ Uf + r.const
    return factor_rows(cov, r.lo - mean, r.hi - mean, Uf)


def factor_rows(cov: np.ndarray, lo: np.ndarray, hi: np.ndarray, U: np.ndarray) -> Factor | None:
    """The prioritized factorization of ``lo <= Y <= hi``, Y ~ N(0, cov), or None when ``cov`` is singular."""
    L, a, b, perm, scale, ok = _factor(cov, lo, hi)
    return Factor(L, a, b, perm, scale, np.asarray(U, float).ravel().copy()) if ok else None


def shifted(pre: Precomputed, factor: Factor, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounds of ``factor``'s ordering for another plan ``U``, and their derivative (R x N*m)."""
    G = -factor.scale[:, None] * pre.rows.U_map[factor.perm]
    d = G @ (np.asarray(U, float).ravel() - factor.U)
    return factor.lo + d, factor.hi + d, G


@numba.njit(cache=True, fastmath=FAST)
def _weights_grad(L: np.ndarray, lo: np.ndarray, hi: np.ndarray, G: np.ndarray,
                  pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights and d log w / dU (forward mode) for bounds lo + G dU, hi + G dU (G may have no columns)."""
    M = pts.shape[0]
    n = L.shape[0]
    P = G.shape[1]
    out = np.zeros(M)
    grad = np.zeros((M, P))
    y = np.empty(n)
    dy = np.empty((n, P))
    dacc = np.empty(P)
    dlogw = np.empty(P)
    for s in range(M):
        w = 1.0
        for p in range(P):
            dlogw[p] = 0.0
        for k in range(n):
            acc = 0.0
            for p in range(P):
                dacc[p] = 0.0
            for j in range(k):
                acc += L[k, j] * y[j]
                for p in range(P):
                    dacc[p] += L[k, j] * dy[j, p]
            a = lo[k] - acc
            b = hi[k] - acc
            u = pts[s, k]
            z, mass = truncated_draw(a, b, u)
            if not mass > 0.0:
                w = 0.0
                break
            w *= mass
            z = min(max(z, a), b)
            y[k] = z
            if P == 0:
                continue
            fa = _pdf(a)
            fb = _pdf(b)
            fz = _pdf(z)
            for p in range(P):
                d = G[k, p] - dacc[p]            # d a / dU = d b / dU
                dlogw[p] += (fb - fa) * d / mass
                dy[k, p] = (fa * (1.0 - u) + fb * u) * d / fz if fz > 0.0 else 0.0
        out[s] = w
        if w > 0.0:
            for p in range(P):
                grad[s, p] = dlogw[p]
    return out, grad


def weights(factor: Factor, points: np.ndarray) -> np.ndarray:
    """Weights (M,) at the factor's own plan."""
    no_gradient = np.zeros((factor.rows, 0))
    return _weights_grad(factor.L, factor.lo, factor.hi, no_gradient, np.ascontiguousarray(points))[0]


def weights_grad(pre: Precomputed, factor: Factor, U: np.ndarray,
                 points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (M,) and d log w / dU (N*m, M) at plan ``U`` in ``factor``'s fixed ordering."""
    lo, hi, G = shifted(pre, factor, U)
    w, g = _weights_grad(factor.L, lo, hi, np.ascontiguousarray(G), np.ascontiguousarray(points))
    return w, g.T


def estimate_dense(factor: Factor, ps: PointSet) -> Estimate:
    """RQMC estimate and standard error over the randomizations for a prioritized factor."""
    w = weights(factor, ps.points)
    means = w.reshape(ps.randomizations, -1).mean(axis=1)
    return Estimate(float(means.mean()), float(means.std(ddof=1) / np.sqrt(ps.randomizations)), ps.size)
