"""Prioritized Genz estimator over the stacked constraint rows (Genz & Bretz variable ordering).

The tube's interval rows stacked over all steps, Y = C X, are Gaussian with a
mean affine in (x0, U) and a covariance that depends on neither.  Genz's
separation of variables works in any order of the rows; taking at each stage
the row with the smallest conditional probability (Genz & Bretz's
prioritization) puts the tight constraints (usually the target at step N)
first, where they are integrated exactly, instead of last as in time order.
Measured on the reference cases this cuts the standard error by 20-700x at the
same number of points, which is why certification uses it; the optimizer keeps
the time-ordered recursion (:mod:`worker.engine.estimators.kernel`), whose exact gradients need
a fixed ordering.

The ordering depends on (x0, U), so the permuted Cholesky factor is rebuilt
per certified plan (O(R^3), compiled).  A singular row covariance (more rows
than noise dimensions, or rows without noise, as when the noise enters only the
velocities) gives fewer variables than rows: the rows left once the noise
dimensions are used up are linear in the earlier variables and become exact
checks, on bounds shrunk by nine times their residual spread so that a passed
check is a row that holds (measured on a double integrator with noise on the
velocity only: 1.2 s and an optimizer stalled on the time-ordered estimator,
16 ms with the checks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import special

from ..support import cores
from ..support.precompute import Precomputed
from ..support.sizes import MAX_ROWS
from .gaussian import Estimate, PointSet
from .kernel import FAST, LOOSE, ndtr, ndtri, pdf, truncated_draw
from .normal import VECTOR_MATH, exp_neg, truncated_block

__all__ = ["MAX_ROWS", "Factor", "row_covariance", "factor_rows", "prioritized", "shifted", "weights", "weights_grad",
           "weights_grad_kernel", "weights_grad_sum",
           "estimate_dense"]

_SINGULAR_TOL = 1e-10        # a residual variance (correlation units) below this times the stage: no new variable
_SHRINK_SD = 9.0             # exact checks hold except with probability 2 Phi(-9) ~ 2e-19 per row
_RESIDUAL_FLOOR = 1e-12      # the smallest residual variance assumed (rounding of the elimination)
_DETERMINISTIC_SLACK = 1e-9  # relative slack of a noise-free row's check (rounding of its mean)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)




def _build_covariance(pre: Precomputed) -> np.ndarray | None:
    R = pre.rows.lo.size
    if R == 0 or R > MAX_ROWS:
        return None
    # x_{k+1} = mean + sum_{j<=k} A_k...A_{j+1} G_j z_j: the rows of step k see C_k times these blocks
    L = np.zeros((R, pre.dim))
    roots: list[np.ndarray] = []
    start = pre.lead_rows            # a belief's K_0 rows come first and see no disturbance
    for st in pre.steps:
        roots = [st.A @ P for P in roots] + [st.GQ]       # GQ is as good a square root as G
        part = st.intervals.C @ np.hstack(roots)
        L[start:start + part.shape[0], :part.shape[1]] = part
        start += part.shape[0]
    cov = L @ L.T
    if pre.x0_cov is not None:       # a belief: x0's part, independent of the disturbance
        X = pre.rows.x0_map
        cov += X @ pre.x0_cov @ X.T
    return cov


def row_covariance(pre: Precomputed) -> np.ndarray | None:
    """Covariance of the stacked rows (built once per precomputation), or None when there are too many rows."""
    return pre.derived("dense.row_covariance", lambda: _build_covariance(pre))


@numba.njit(cache=True, fastmath=FAST)
def _factor(cov: np.ndarray, lo: np.ndarray,
            hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Prioritized, scaled Cholesky: (L, lo, hi, perm, scale, rank).

    Row k of the result is original row ``perm[k]``, its bounds are the original
    ones times ``scale[k]``.  Rows ``k < rank`` have a unit diagonal and one standard
    normal each; the rows after them are linear in those (a singular covariance:
    more rows than noise dimensions, or rows without noise) and become exact checks
    ``lo[k] <= sum_j L[k, j] y_j <= hi[k]`` on bounds shrunk by ``_SHRINK_SD`` times
    the residual standard deviation the elimination leaves them (at least the
    rounding floor), so that passing the check implies the row holds except with
    probability 2 Phi(-_SHRINK_SD) ~ 1e-19, under the rounding margin of a factor.
    """
    n = cov.shape[0]
    c = cov.copy()
    a = lo.copy()
    b = hi.copy()
    perm = np.arange(n)
    scale = np.ones(n)
    d = np.empty(n)
    for i in range(n):
        d[i] = math.sqrt(max(cov[i, i], 0.0))
        if d[i] > 0.0:
            a[i] /= d[i]
            b[i] /= d[i]
            scale[i] = 1.0 / d[i]
    for i in range(n):
        for j in range(n):
            c[i, j] = cov[i, j] / (d[i] * d[j]) if d[i] > 0.0 and d[j] > 0.0 else 0.0
    y = np.zeros(n)
    rank = n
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
            mass = ndtr(lb) - ndtr(la) if la <= 0.0 else ndtr(-la) - ndtr(-lb)
            if mass < best_mass:
                best_mass = mass
                best = i
        if best < 0:           # every row left is (numerically) a combination of the first k
            rank = k
            break
        if best != k:          # swap variables k and best: whole rows and columns of the working matrix
            _swap(c, a, b, scale, perm, d, k, best)
        ck = math.sqrt(c[k, k])
        s = 0.0
        for j in range(k):
            s += c[k, j] * y[j]
        la = (a[k] - s) / ck
        lb = (b[k] - s) / ck
        for i in range(k + 1, n):      # the lower triangle only: rows are contiguous, columns are not
            c[i, k] /= ck
        for i in range(k + 1, n):
            cik = c[i, k]
            for j in range(k + 1, i + 1):
                c[i, j] -= cik * c[j, k]
        mass = best_mass
        if mass > 1e-300:
            y[k] = (pdf(la) - pdf(lb)) / mass
        elif la > 0.0:
            y[k] = la
        else:
            y[k] = lb
        for j in range(k):
            c[k, j] /= ck
        c[k, k] = 1.0
        a[k] /= ck
        b[k] /= ck
        scale[k] /= ck
    for k in range(rank, n):   # the exact checks: shrink by the residual spread (none for noise-free rows)
        if d[k] > 0.0:
            slack = _SHRINK_SD * math.sqrt(max(c[k, k], _RESIDUAL_FLOOR))
        else:
            nearest = min(abs(a[k]), abs(b[k]))
            slack = _DETERMINISTIC_SLACK * (1.0 + nearest) if math.isfinite(nearest) else 0.0
        a[k] += slack
        b[k] -= slack
        for j in range(rank, k + 1):
            c[k, j] = 0.0
    for k in range(n):         # the upper triangle was never kept up to date
        for j in range(k + 1, n):
            c[k, j] = 0.0
    return c, a, b, perm, scale, rank


@numba.njit(cache=True)
def _swap(c: np.ndarray, a: np.ndarray, b: np.ndarray, scale: np.ndarray, perm: np.ndarray, d: np.ndarray,
          k: int, i: int) -> None:
    """Exchange variables ``k < i`` of the working factorization, whose symmetric part is kept in the
    lower triangle: the finished columns of both rows, then the trailing block (as LAPACK's syswapr)."""
    n = c.shape[0]
    for j in range(k):
        c[k, j], c[i, j] = c[i, j], c[k, j]
    c[k, k], c[i, i] = c[i, i], c[k, k]
    for j in range(k + 1, i):
        c[j, k], c[i, j] = c[i, j], c[j, k]
    for j in range(i + 1, n):
        c[j, k], c[j, i] = c[j, i], c[j, k]
    a[k], a[i] = a[i], a[k]
    b[k], b[i] = b[i], b[k]
    scale[k], scale[i] = scale[i], scale[k]
    perm[k], perm[i] = perm[i], perm[k]
    d[k], d[i] = d[i], d[k]


@dataclass(frozen=True)
class Factor:
    """A prioritized factorization for one plan: ``lo <= L y <= hi`` row by row, y ~ N(0, I).

    Row k is stacked row ``perm[k]`` scaled by ``scale[k]``; only the bounds depend
    on the plan, so the same factor (same ordering) serves nearby plans too.  The
    first ``rank`` rows carry one variable each; the rest are exact checks.
    """

    L: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    perm: np.ndarray
    scale: np.ndarray
    rank: int
    U: np.ndarray          # the plan the bounds are for (N*m, flattened)

    @property
    def rows(self) -> int:
        return self.L.shape[0]

    @property
    def dims(self) -> int:
        """The dimension of its point sets (one unused coordinate when every row is a check)."""
        return max(self.rank, 1)


def prioritized(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> Factor | None:
    """The prioritized factorization for the plan, or None when there are too many rows (time-ordered)."""
    cov = row_covariance(pre)
    if cov is None:
        return None
    r = pre.rows
    Uf = np.asarray(U, float).ravel()
    mean = r.x0_map @ np.asarray(x0, float) + r.U_map @ Uf + r.const
    return factor_rows(cov, r.lo - mean, r.hi - mean, Uf)


def factor_rows(cov: np.ndarray, lo: np.ndarray, hi: np.ndarray, U: np.ndarray) -> Factor:
    """The prioritized factorization of ``lo <= Y <= hi``, Y ~ N(0, cov) (``cov`` PSD, singular allowed)."""
    L, a, b, perm, scale, rank = _factor(cov, lo, hi)
    return Factor(L, a, b, perm, scale, int(rank), np.asarray(U, float).ravel().copy())


def shifted(pre: Precomputed, factor: Factor, U: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounds of ``factor``'s ordering for another plan ``U``, and their derivative (R x N*m)."""
    G = -factor.scale[:, None] * pre.rows.U_map[factor.perm]
    d = G @ (np.asarray(U, float).ravel() - factor.U)
    return factor.lo + d, factor.hi + d, G


@numba.njit(cache=True, fastmath=FAST)
def weights_grad_kernel(L: np.ndarray, lo: np.ndarray, hi: np.ndarray, rank: int, G: np.ndarray,
                        pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (M,) and d log w / dU (M, P) of every sample (forward mode) for bounds lo + G dU, hi + G dU.

    One sample at a time with scipy's special functions: the reference the vector kernels are tested
    against, and the per-sample gradients of :func:`weights_grad` (the optimizer takes the sums of
    :func:`weights_grad_sum`).

    ``pts`` has ``rank`` columns: rows from ``rank`` on are exact checks (no variable, no gradient).
    A row whose interval reaches past ``LOOSE`` on both sides has mass 1 and the untruncated draw
    (:func:`~worker.engine.estimators.kernel.truncated_draw`): nothing of it depends on the plan (its terms are
    below 1e-15), so its gradient is not formed and later rows sum only over the other rows.
    """
    M = pts.shape[0]
    n = L.shape[0]
    P = G.shape[1]
    out = np.zeros(M)
    grad = np.zeros((M, P))
    y = np.empty(n)
    dy = np.empty((n, P))
    dacc = np.empty(P)
    dlogw = np.empty(P)
    active = np.empty(n, dtype=np.int64)      # the rows drawn so far whose draw depends on the plan
    for s in range(M):
        w = 1.0
        for p in range(P):
            dlogw[p] = 0.0
        na = 0
        for k in range(n):
            acc = 0.0
            if k >= rank:
                for j in range(rank):
                    acc += L[k, j] * y[j]
                if not (lo[k] <= acc <= hi[k]):
                    w = 0.0
                    break
                continue
            for j in range(k):
                acc += L[k, j] * y[j]
            a = lo[k] - acc
            b = hi[k] - acc
            u = pts[s, k]
            if a < -LOOSE and b > LOOSE:
                y[k] = min(max(ndtri(u), a), b)
                continue
            for p in range(P):
                dacc[p] = 0.0
            for t in range(na):
                j = active[t]
                Lkj = L[k, j]
                for p in range(P):
                    dacc[p] += Lkj * dy[j, p]
            z, mass = truncated_draw(a, b, u)
            if not mass > 0.0:
                w = 0.0
                break
            w *= mass
            z = min(max(z, a), b)
            y[k] = z
            fa = pdf(a)
            fb = pdf(b)
            fz = pdf(z)
            for p in range(P):
                d = G[k, p] - dacc[p]            # d a / dU = d b / dU
                dlogw[p] += (fb - fa) * d / mass
                dy[k, p] = (fa * (1.0 - u) + fb * u) * d / fz if fz > 0.0 else 0.0
            active[na] = k
            na += 1
        out[s] = w
        if w > 0.0:
            for p in range(P):
                grad[s, p] = dlogw[p]
    return out, grad


_LANES = 64   # samples advanced together through the rows of L
_SPLIT_ROWS = 2048   # a set this large is worth the hand-off to a borrowed core (about 1 ms of weights)
_VECTOR = 16  # the packed loops run to a multiple of this (LLVM's vector width times its interleave)


@numba.njit(inline="always")
def _alive(w: np.ndarray, count: int) -> bool:
    """Whether any of the block's first ``count`` samples still has a positive weight."""
    for s in range(count):
        if w[s] > 0.0:
            return True
    return False


@numba.njit(cache=True, nogil=True, fastmath=VECTOR_MATH, error_model="numpy")
def _weights(L: np.ndarray, lo: np.ndarray, hi: np.ndarray, rank: int, pts: np.ndarray,
             normals: np.ndarray) -> np.ndarray:
    """The weights of :func:`weights_grad_kernel` without gradients, ``_LANES`` samples at a time.

    Per row of L, the block's samples still alive whose interval is tight (not past ``LOOSE`` on
    both sides: those have mass 1 and the untruncated draw, from ``normals``, the points'
    quantiles) are packed together and their masses and draws computed by
    :func:`~.normal.truncated_block`, in vector code (the loop it replaced called scipy's special
    functions sample by sample: 0.87 against 0.48 us a sample on the double integrator's final sets;
    ``python -m bench.kernels`` times both against the scalar reference).  The last row, which no
    row after it depends on, needs no draw.
    """
    M = pts.shape[0]
    n = L.shape[0]
    m = min(n, rank)
    out = np.zeros(M)
    y = np.zeros((max(m, 1), _LANES))
    w = np.empty(_LANES)
    acc = np.empty(_LANES)
    room = _LANES + _VECTOR
    lane = np.empty(room, dtype=np.int64)       # the packed samples of a row, and their
    work = np.empty((6, room))                  # their interval ends, coordinates, then masses and draws
    first, last, u, mass = work[0], work[1], work[2], work[3]
    for start in range(0, M, _LANES):
        nb = min(_LANES, M - start)
        for s in range(nb):
            w[s] = 1.0
        for k in range(n):
            for s in range(nb):
                acc[s] = 0.0
            for j in range(min(k, rank)):
                Lkj = L[k, j]
                if Lkj != 0.0:
                    yj = y[j]                       # 1-D views: the vector loops need unit strides
                    for s in range(nb):
                        acc[s] += Lkj * yj[s]
            lok = lo[k]
            hik = hi[k]
            if k >= rank:                           # an exact check
                for s in range(nb):
                    w[s] = w[s] if lok <= acc[s] <= hik else 0.0
                continue
            yk = y[k]
            nt = 0
            for s in range(nb):                     # branch-free: every store made, the count moved or not
                a = lok - acc[s]
                b = hik - acc[s]
                loose = a < -LOOSE and b > LOOSE
                yk[s] = normals[start + s, k]
                lane[nt] = s
                first[nt] = a
                last[nt] = b
                u[nt] = pts[start + s, k]
                nt += 0 if loose or not w[s] > 0.0 else 1
            if nt == 0:
                continue
            padded = -(-nt // _VECTOR) * _VECTOR    # whole vector iterations: no scalar remainder loop
            for t in range(nt, padded):
                first[t] = -1.0
                last[t] = 1.0
                u[t] = 0.5
            truncated_block(work, padded, k < n - 1)
            if k < n - 1:
                for t in range(nt):
                    yk[lane[t]] = u[t]
            for t in range(nt):
                s = lane[t]
                w[s] = w[s] * mass[t] if mass[t] > 0.0 else 0.0
            if not _alive(w, nb):
                break
        for s in range(nb):
            out[start + s] = w[s]
    return out


_GRAD_LANES = 64   # a block's gradients, rank x P x 64 numbers, stay within the second-level cache


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def _pdf(x: float) -> float:
    return exp_neg(-0.5 * x * x) * _INV_SQRT2PI


@numba.njit(cache=True, fastmath=VECTOR_MATH, error_model="numpy")
def weights_grad_sum(L: np.ndarray, lo: np.ndarray, hi: np.ndarray, rank: int, G: np.ndarray, pts: np.ndarray,
                     normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (M,) and the sum over the samples of w d log w / dU (P,): the optimizer's surrogate and
    its gradient (the mean weight's gradient times M), in vector code.

    The same recursion as :func:`weights_grad_kernel` (which gives per-sample gradients), a block
    of ``_GRAD_LANES`` samples at a time as :func:`_weights` does: the tight intervals' masses and
    draws packed into :func:`~.normal.truncated_block`, the forward-mode derivatives in loops over
    the block's samples.  A row loose for a sample (mass 1, the untruncated draw from ``normals``)
    carries no derivative; a row loose for every sample of the block is left out of later rows'
    sums.  A sample whose d log w is not finite (a mass that underflowed) is left out of the sum.
    1.5x the scalar kernel on the double integrator's 64-point optimizer sets with 10 inputs
    (``python -m bench.kernels``), which is most of the optimizer's time.
    """
    M = pts.shape[0]
    n = L.shape[0]
    P = G.shape[1]
    m = max(min(n, rank), 1)
    out = np.zeros(M)
    total = np.zeros(P)
    B = _GRAD_LANES
    y = np.zeros((m, B))
    dy = np.zeros(m * P * B)                    # d y[j] / dU[p] of sample s at (j P + p) B + s
    dlogw = np.empty(P * B)                     # d log w / dU[p] of sample s at p B + s
    dacc = np.empty(P * B)
    w = np.empty(B)
    acc = np.empty(B)
    lane_mass = np.empty(B)
    grow = np.empty(B)                          # d log mass / d(bound shift): (phi(b) - phi(a)) / mass
    gdraw = np.empty(B)                         # d z / d(bound shift)
    drawn = np.zeros(n, dtype=np.bool_)         # rows tight for some sample of the block
    room = B + _VECTOR
    lane = np.empty(room, dtype=np.int64)
    work = np.empty((6, room))
    first, last, u, mass = work[0], work[1], work[2], work[3]
    ua = np.empty(room)                         # the coordinates and phi at both ends, kept past the draw
    fa = np.empty(room)
    fb = np.empty(room)
    for start in range(0, M, B):
        nb = min(B, M - start)
        for s in range(nb):
            w[s] = 1.0
        dlogw[:] = 0.0
        for k in range(n):
            drawn[k] = False
            for s in range(nb):
                acc[s] = 0.0
            for j in range(min(k, rank)):
                Lkj = L[k, j]
                if Lkj != 0.0:
                    yj = y[j]
                    for s in range(nb):
                        acc[s] += Lkj * yj[s]
            lok = lo[k]
            hik = hi[k]
            if k >= rank:                           # an exact check: no variable, no derivative
                for s in range(nb):
                    w[s] = w[s] if lok <= acc[s] <= hik else 0.0
                continue
            yk = y[k]
            for s in range(B):                      # lanes past nb too: their (unused) derivatives stay 0
                lane_mass[s] = 1.0
                grow[s] = 0.0
                gdraw[s] = 0.0
            nt = 0
            for s in range(nb):
                a = lok - acc[s]
                b = hik - acc[s]
                loose = a < -LOOSE and b > LOOSE
                yk[s] = min(max(normals[start + s, k], a), b)
                lane[nt] = s
                first[nt] = a
                last[nt] = b
                u[nt] = pts[start + s, k]
                nt += 0 if loose or not w[s] > 0.0 else 1
            if nt > 0:
                drawn[k] = True
                padded = -(-nt // _VECTOR) * _VECTOR
                for t in range(nt, padded):
                    first[t] = -1.0
                    last[t] = 1.0
                    u[t] = 0.5
                for t in range(padded):
                    ua[t] = u[t]
                    fa[t] = _pdf(first[t])
                    fb[t] = _pdf(last[t])
                truncated_block(work, padded, True)
                for t in range(padded):
                    fz = _pdf(u[t])
                    mass[t] = mass[t] if mass[t] > 0.0 else 0.0
                    first[t] = (fb[t] - fa[t]) / mass[t] if mass[t] > 0.0 else 0.0
                    last[t] = (fa[t] * (1.0 - ua[t]) + fb[t] * ua[t]) / fz if fz > 0.0 else 0.0
                for t in range(nt):
                    s = lane[t]
                    yk[s] = u[t]
                    lane_mass[s] = mass[t]
                    grow[s] = first[t]
                    gdraw[s] = last[t]
                PB = P * B                          # flat arrays, offsets by hand: long unit-stride loops
                for p in range(P):
                    Gkp = G[k, p]
                    for s in range(B):
                        dacc[p * B + s] = Gkp
                for j in range(k):
                    Lkj = L[k, j]
                    if drawn[j] and Lkj != 0.0:
                        jp = j * PB
                        for i in range(PB):
                            dacc[i] -= Lkj * dy[jp + i]          # d a / dU = d b / dU
                for p in range(P):
                    dp = p * B
                    kp = k * PB + dp
                    for s in range(B):
                        dlogw[dp + s] += grow[s] * dacc[dp + s]
                        dy[kp + s] = gdraw[s] * dacc[dp + s]
                for s in range(nb):
                    w[s] = w[s] * lane_mass[s]
            if not _alive(w, nb):
                break
        for s in range(nb):
            out[start + s] = w[s]
            finite = w[s] > 0.0
            for p in range(P):
                finite = finite and math.isfinite(dlogw[p * B + s])
            if finite:
                for p in range(P):
                    total[p] += w[s] * dlogw[p * B + s]
    return out, total


def weights(factor: Factor, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
    """Weights (M,) at the factor's own plan; ``normals``, the points' normal quantiles, save work
    when given (a cached point set keeps them).  A large set is split with an idle worker's core
    (:func:`~worker.engine.support.cores.split`: the same weights)."""
    pts = np.ascontiguousarray(points)
    nrm = np.ascontiguousarray(normals) if normals is not None else special.ndtri(pts)
    return cores.split(lambda a, b: _weights(factor.L, factor.lo, factor.hi, factor.rank, pts[a:b], nrm[a:b]),
                       pts.shape[0], _SPLIT_ROWS)


def weights_grad(pre: Precomputed, factor: Factor, U: np.ndarray,
                 points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weights (M,) and d log w / dU (N*m, M) at plan ``U`` in ``factor``'s fixed ordering."""
    lo, hi, G = shifted(pre, factor, U)
    w, g = weights_grad_kernel(factor.L, lo, hi, factor.rank, np.ascontiguousarray(G), np.ascontiguousarray(points))
    return w, g.T


def estimate_dense(factor: Factor, ps: PointSet) -> Estimate:
    """RQMC estimate and standard error over the randomizations for a prioritized factor."""
    w = weights(factor, ps.points, ps.normals)
    means = ps.means(w)
    return Estimate(float(means.mean()), float(means.std(ddof=1) / np.sqrt(ps.randomizations)), ps.size)
