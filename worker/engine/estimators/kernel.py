"""Compiled Genz recursion (numba): weights and forward-mode gradients in one fused loop.

The numpy formulation of the recursion is dominated by interpreter overhead
(a few dozen array operations per whitened coordinate); fused into one scalar
loop per sample it runs several times faster, and the forward-mode gradient
(which the optimizer calls on small point sets) becomes almost free.  The
per-problem data is packed once into padded arrays (:func:`packed`).  The kernel is
single-threaded on purpose: the service runs one worker process per core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import llvmlite.binding as llvm
import numba
import numpy as np
from numba.extending import get_cython_function_address

from ..support.precompute import Precomputed

__all__ = ["FAST", "LOOSE", "Packed", "ndtr", "ndtri", "packed", "pdf", "run", "truncated_draw", "truncated_mass"]

llvm.add_symbol("reachavoid_cephes_ndtri", get_cython_function_address("scipy.special.cython_special", "ndtri"))
_cephes_ndtri: Any = numba.types.ExternalFunction("reachavoid_cephes_ndtri",
                                                  numba.types.float64(numba.types.float64, numba.types.intc))
"""scipy.special's ndtri as a C function (its second argument is Cython's skip-dispatch flag)."""

_SQRT2 = math.sqrt(2.0)
LOOSE = 8.5             # standard deviations: 2 Phi(-8.5) ~ 2e-17 < the 4 eps allowed per factor
_SQRT2PI = math.sqrt(2.0 * math.pi)
_CHUNK = 64
FAST = {"reassoc", "contract", "nsz", "arcp"}
"""numba fast-math flags that let loops vectorize; *not* the no-NaN/no-inf ones, since infinite
interval ends are meaningful here (measured 2x on the gradient kernel, 2.3x on the dense one)."""


@dataclass(frozen=True)
class Packed:
    A: np.ndarray        # (N, n, n)
    B: np.ndarray        # (N, n, m)
    c: np.ndarray        # (N, n)
    GQ: np.ndarray       # (N, n, rmax)
    C: np.ndarray        # (N, qmax, n)
    lo: np.ndarray       # (N, qmax)
    hi: np.ndarray       # (N, qmax)
    T: np.ndarray        # (N, qmax, rmax) whitened constraint rows
    ptr: np.ndarray      # (N, rmax + 1) row pointers per variable into order
    order: np.ndarray    # (N, qmax) row indices grouped by variable
    fixed: np.ndarray    # (N, qmax) row indices of deterministic rows
    nfixed: np.ndarray   # (N,)
    q: np.ndarray        # (N,)
    r: np.ndarray        # (N,)


def _pack(pre: Precomputed) -> Packed:
    N, n, m = pre.N, pre.n, pre.m
    qmax = max(1, max(st.intervals.C.shape[0] for st in pre.steps))
    rmax = max(1, max(st.r for st in pre.steps))
    GQ = np.zeros((N, n, rmax))
    C = np.zeros((N, qmax, n))
    lo = np.zeros((N, qmax))
    hi = np.zeros((N, qmax))
    T = np.zeros((N, qmax, rmax))
    ptr = np.zeros((N, rmax + 1), dtype=np.int64)
    order = np.zeros((N, qmax), dtype=np.int64)
    fixed = np.zeros((N, qmax), dtype=np.int64)
    nfixed = np.zeros(N, dtype=np.int64)
    q = np.zeros(N, dtype=np.int64)
    r = np.zeros(N, dtype=np.int64)
    for k, st in enumerate(pre.steps):
        qk = st.intervals.C.shape[0]
        q[k], r[k] = qk, st.r
        GQ[k, :, :st.r] = st.GQ
        C[k, :qk] = st.intervals.C
        lo[k, :qk], hi[k, :qk] = st.intervals.lo, st.intervals.hi
        pos = 0
        by_j = {v.j: v for v in st.variables}
        for j in range(st.r):
            ptr[k, j] = pos
            v = by_j.get(j)
            if v is not None:
                for t, i in enumerate(v.rows):
                    order[k, pos] = i
                    T[k, i, :j] = v.prev[t]
                    T[k, i, j] = v.pivot[t]
                    pos += 1
        ptr[k, st.r:] = pos
        nfixed[k] = st.fixed_rows.size
        fixed[k, :st.fixed_rows.size] = st.fixed_rows
    return Packed(np.stack([st.A for st in pre.steps]), np.stack([st.B for st in pre.steps]).reshape(N, n, m),
                  np.stack([st.c for st in pre.steps]), GQ, C, lo, hi, T, ptr, order, fixed, nfixed, q, r)


def packed(pre: Precomputed) -> Packed:
    """The packed kernel data for ``pre``, built once per precomputation."""
    return pre.derived("kernel.packed", lambda: _pack(pre))


@numba.njit(cache=True)
def ndtr(x: float) -> float:
    return 0.5 * math.erfc(-x / _SQRT2)


@numba.njit(cache=True)
def ndtri(p: float) -> float:
    """Inverse normal CDF: scipy's own (Cephes ``ndtri``, accurate to a few ulps), called from compiled code.

    A third of the time of the rational approximation with a Halley step it replaces
    (11 against 32 ns a call), and one less hand-written special function.
    """
    return _cephes_ndtri(p, 0)


@numba.njit(cache=True)
def pdf(x: float) -> float:
    if math.isinf(x):
        return 0.0
    return math.exp(-0.5 * x * x) / _SQRT2PI


@numba.njit(cache=True)
def truncated_draw(a: float, b: float, u: float) -> tuple[float, float]:
    """``(z, mass)``: the inverse-CDF draw at ``u`` of a standard normal restricted to ``[a, b]``, and ``P(a < Z < b)``.

    Both ends in the upper tail are mirrored into the lower one, where ``ndtr`` keeps its precision.
    An end past ``LOOSE`` (a tail below 1e-17) is left out when the mass is at least 1/2, so that
    what is dropped stays below 2e-17 of the mass, inside the rounding allowance per factor: both
    ends past it (most safe-set rows of early steps) give the mass 1 and the untruncated draw
    without a normal CDF, one end past it one CDF instead of two.
    """
    if a < -LOOSE:
        if b > LOOSE:
            return ndtri(u), 1.0
        if b >= 0.0:
            mass = ndtr(b)
            return ndtri(u * mass), mass
    elif b > LOOSE and a <= 0.0:
        mass = ndtr(-a)
        return -ndtri((1.0 - u) * mass), mass
    if a > 0.0:
        pa = ndtr(-b)
        mass = ndtr(-a) - pa
        return -ndtri(pa + (1.0 - u) * mass), mass
    pa = ndtr(a)
    mass = ndtr(b) - pa
    return ndtri(pa + u * mass), mass


@numba.njit(cache=True)
def truncated_mass(a: float, b: float) -> float:
    """The mass of :func:`truncated_draw` alone (for a variable no later row depends on)."""
    if a < -LOOSE:
        if b > LOOSE:
            return 1.0
        if b >= 0.0:
            return ndtr(b)
    elif b > LOOSE and a <= 0.0:
        return ndtr(-a)
    if a > 0.0:
        return ndtr(-a) - ndtr(-b)
    return ndtr(b) - ndtr(a)


@numba.njit(cache=True, fastmath=FAST)
def _run(x0: np.ndarray, U: np.ndarray, pts: np.ndarray, grad: bool, A: np.ndarray, B: np.ndarray, c: np.ndarray,
         GQ: np.ndarray, C: np.ndarray, lo: np.ndarray, hi: np.ndarray, T: np.ndarray, ptr: np.ndarray,
         order: np.ndarray, fixed: np.ndarray, nfixed: np.ndarray, q: np.ndarray,
         r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    M = pts.shape[0]
    N, n, _ = A.shape
    m = B.shape[2]
    qmax = C.shape[1]
    rmax = GQ.shape[2]
    P = N * m if grad else 0
    w_out = np.zeros(M)
    g_out = np.zeros((M, P))
    nchunks = (M + _CHUNK - 1) // _CHUNK
    for ch in range(nchunks):
        x = np.empty(n)
        mean = np.empty(n)
        beta = np.empty(qmax)
        z = np.empty(rmax)
        dx = np.empty((P, n))
        dmean = np.empty((P, n))
        dbeta = np.empty((P, qmax))
        dz = np.empty((P, rmax))
        dlogw = np.empty(P)
        da = np.empty(P)
        db = np.empty(P)
        for s in range(ch * _CHUNK, min(M, (ch + 1) * _CHUNK)):
            for i in range(n):
                x[i] = x0[i]
            for p in range(P):
                dlogw[p] = 0.0
                for i in range(n):
                    dx[p, i] = 0.0
            logw = 0.0
            alive = True
            col = 0
            for k in range(N):
                pact = (k + 1) * m if grad else 0
                for i in range(n):
                    acc = c[k, i]
                    for h in range(n):
                        acc += A[k, i, h] * x[h]
                    for h in range(m):
                        acc += B[k, i, h] * U[k, h]
                    mean[i] = acc
                for p in range(pact):
                    for i in range(n):
                        acc = 0.0
                        for h in range(n):
                            acc += A[k, i, h] * dx[p, h]
                        dmean[p, i] = acc
                if grad:
                    for h in range(m):
                        for i in range(n):
                            dmean[k * m + h, i] += B[k, i, h]
                for i in range(q[k]):
                    acc = 0.0
                    for h in range(n):
                        acc += C[k, i, h] * mean[h]
                    beta[i] = acc
                    for p in range(pact):
                        acc = 0.0
                        for h in range(n):
                            acc += C[k, i, h] * dmean[p, h]
                        dbeta[p, i] = acc
                for t in range(nfixed[k]):
                    i = fixed[k, t]
                    if beta[i] < lo[k, i] or beta[i] > hi[k, i]:
                        alive = False
                if not alive:
                    break
                for j in range(r[k]):
                    u = pts[s, col + j]
                    if ptr[k, j] == ptr[k, j + 1]:          # unconstrained coordinate
                        z[j] = ndtri(u)
                        for p in range(pact):
                            dz[p, j] = 0.0
                        continue
                    a = -math.inf
                    b = math.inf
                    ia = -1
                    ib = -1
                    for t in range(ptr[k, j], ptr[k, j + 1]):
                        i = order[k, t]
                        acc = beta[i]
                        for h in range(j):
                            acc += T[k, i, h] * z[h]
                        piv = T[k, i, j]
                        e_lo = (lo[k, i] - acc) / piv
                        e_hi = (hi[k, i] - acc) / piv
                        if piv < 0.0:
                            e_lo, e_hi = e_hi, e_lo
                        if e_lo > a:
                            a = e_lo
                            ia = i
                        if e_hi < b:
                            b = e_hi
                            ib = i
                    if not a < b:
                        alive = False
                        break
                    zz, mass = truncated_draw(a, b, u)
                    if not mass > 0.0:
                        alive = False
                        break
                    zz = min(max(zz, a), b)
                    logw += math.log(mass)
                    z[j] = zz
                    if pact:
                        fa = pdf(a)
                        fb = pdf(b)
                        fz = pdf(zz)
                        for p in range(pact):
                            da[p] = 0.0
                            db[p] = 0.0
                            if ia >= 0:
                                acc = dbeta[p, ia]
                                for h in range(j):
                                    acc += T[k, ia, h] * dz[p, h]
                                da[p] = -acc / T[k, ia, j]
                            if ib >= 0:
                                acc = dbeta[p, ib]
                                for h in range(j):
                                    acc += T[k, ib, h] * dz[p, h]
                                db[p] = -acc / T[k, ib, j]
                            dlogw[p] += (fb * db[p] - fa * da[p]) / mass
                            dz[p, j] = (fa * (1.0 - u) * da[p] + fb * u * db[p]) / fz if fz > 0.0 else 0.0
                if not alive:
                    break
                col += r[k]
                for i in range(n):
                    acc = mean[i]
                    for h in range(r[k]):
                        acc += GQ[k, i, h] * z[h]
                    x[i] = acc
                    for p in range(pact):
                        acc = dmean[p, i]
                        for h in range(r[k]):
                            acc += GQ[k, i, h] * dz[p, h]
                        dx[p, i] = acc
            if alive:
                w_out[s] = math.exp(logw)
                for p in range(P):
                    g_out[s, p] = dlogw[p]
    return w_out, g_out


def run(pk: Packed, x0: np.ndarray, U: np.ndarray, points: np.ndarray,
        gradient: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Weights (M,) and, with ``gradient``, d log w / dU flattened, shape (N*m, M)."""
    w, g = _run(np.ascontiguousarray(x0, dtype=float), np.ascontiguousarray(U, dtype=float),
                np.ascontiguousarray(points), gradient, pk.A, pk.B, pk.c, pk.GQ, pk.C, pk.lo, pk.hi, pk.T,
                pk.ptr, pk.order, pk.fixed, pk.nfixed, pk.q, pk.r)
    return w, (g.T if gradient else None)
