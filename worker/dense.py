"""Prioritized Genz estimator over the stacked constraint rows (Genz & Bretz variable ordering).

The tube's interval rows stacked over all steps, Y = C X, are Gaussian with a
mean affine in (x0, U) and a covariance that depends on neither.  Genz's
separation of variables works in any order of the rows; taking at each stage
the row with the smallest conditional probability (Genz & Bretz's
prioritization) puts the tight constraints (usually the target at step N)
first, where they are integrated exactly, instead of last as in time order.
Measured on the reference cases this cuts the standard error by 20-700x at the
same number of points, which is why certification uses it; the optimizer keeps
the time-ordered recursion (:mod:`worker.kernel`), whose exact gradients need
a fixed ordering.

The ordering depends on (x0, U), so the permuted Cholesky factor is rebuilt
per certified plan (O(R^3), compiled).  A singular row covariance (more rows
than noise dimensions, or noise-free directions) is left to the time-ordered
estimator, which handles it exactly.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import numba
import numpy as np

from .gaussian import Estimate, PointSet
from .kernel import FAST, _ndtr, _ndtri, _pdf
from .precompute import Precomputed

__all__ = ["MAX_ROWS", "row_covariance", "prioritized", "weights", "estimate_dense"]

MAX_ROWS = 800          # above this the O(R^3) factorization per plan costs more than it saves
_SINGULAR_TOL = 1e-10


_cache: OrderedDict[str, np.ndarray | None] = OrderedDict()
_lock = threading.Lock()


def _build_covariance(pre: Precomputed) -> np.ndarray | None:
    R = pre.rows.lo.size
    if R == 0 or R > MAX_ROWS:
        return None
    n = pre.n
    # noise part of x_{k+1}: sum_j Phi(k+1 <- j+1) G_j z_j; stack its square roots per step
    blocks: list[np.ndarray] = []
    roots = np.zeros((0, n, 0))
    rows = []
    for st in pre.steps:
        G = st.GQ                                    # n x r (any square root of the step noise works)
        roots = [st.A @ P for P in roots] + [G]
        S = np.hstack(roots)                         # n x (k+1) r: x_{k+1} = mean + S z_{0..k}
        rows.append(st.intervals.C @ S)
        blocks.append(S)
    D = sum(st.r for st in pre.steps)
    L = np.zeros((R, D))
    start = 0
    for part in rows:
        L[start:start + part.shape[0], :part.shape[1]] = part
        start += part.shape[0]
    return L @ L.T


def row_covariance(pre: Precomputed) -> np.ndarray | None:
    """Covariance of the stacked rows (cached per problem), or None when there are too many rows."""
    with _lock:
        if pre.key in _cache:
            _cache.move_to_end(pre.key)
            return _cache[pre.key]
    cov = _build_covariance(pre)
    with _lock:
        _cache[pre.key] = cov
        while len(_cache) > 8:
            _cache.popitem(last=False)
    return cov


@numba.njit(cache=True, fastmath=FAST)
def _factor(cov, lo, hi):
    """Prioritized, scaled Cholesky: (L with unit diagonal, lo, hi, ok); ok False if singular."""
    n = cov.shape[0]
    c = cov.copy()
    a = lo.copy()
    b = hi.copy()
    for i in range(n):
        d = math.sqrt(max(cov[i, i], 0.0))
        if d == 0.0:
            return c, a, b, False
        a[i] /= d
        b[i] /= d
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
            return c, a, b, False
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
    return c, a, b, True


def prioritized(pre: Precomputed, x0: np.ndarray, U: np.ndarray):
    """(L, lo, hi) of the prioritized factorization for the plan, or None (use time order)."""
    cov = row_covariance(pre)
    if cov is None:
        return None
    r = pre.rows
    mean = r.x0_map @ np.asarray(x0, float) + r.U_map @ np.asarray(U, float).ravel() + r.const
    L, lo, hi, ok = _factor(cov, r.lo - mean, r.hi - mean)
    return (L, lo, hi) if ok else None


@numba.njit(cache=True, fastmath=FAST)
def _weights(L, lo, hi, pts):
    M = pts.shape[0]
    n = L.shape[0]
    out = np.zeros(M)
    y = np.empty(n)
    for s in range(M):
        w = 1.0
        for k in range(n):
            acc = 0.0
            for j in range(k):
                acc += L[k, j] * y[j]
            a = lo[k] - acc
            b = hi[k] - acc
            u = pts[s, k]
            if a > 0.0:
                pa = _ndtr(-b)
                mass = _ndtr(-a) - pa
                z = -_ndtri(pa + (1.0 - u) * mass)
            else:
                pa = _ndtr(a)
                mass = _ndtr(b) - pa
                z = _ndtri(pa + u * mass)
            if not mass > 0.0:
                w = 0.0
                break
            w *= mass
            y[k] = min(max(z, a), b)
        out[s] = w
    return out


def weights(factor, points: np.ndarray) -> np.ndarray:
    L, lo, hi = factor
    return _weights(L, lo, hi, np.ascontiguousarray(points))


def estimate_dense(factor, ps: PointSet) -> Estimate:
    """RQMC estimate and standard error over the randomizations for a prioritized factor."""
    w = weights(factor, ps.points)
    means = w.reshape(ps.randomizations, -1).mean(axis=1)
    return Estimate(float(means.mean()), float(means.std(ddof=1) / np.sqrt(ps.randomizations)), ps.size)
