"""Compiled ascent over a box input set: projected quasi-Newton with the objective inside the loop.

Boole's two objectives and the FTBU surrogate share one form: every stacked row
``i`` has bounds affine in the plan, ``lo_i(U) = lo0_i + G_i . U`` and
``hi_i(U) = hi0_i + G_i . U`` (standardized rows for Boole's bound, the rows of
a prioritized factor for the surrogate).  With the objective compiled next to
the optimizer an iteration costs what its evaluation costs: scipy's L-BFGS-B
spent ~0.3 ms of Python around each evaluation of a 10-variable problem (twenty
times Boole's objective itself).

The method is the two-metric projection (Bertsekas): variables at a bound whose
gradient points outward are held; an L-BFGS direction on the others; an Armijo
search along the projected path, so every iterate is feasible and the value
never decreases.  It stops when the Frank-Wolfe gap (for a concave objective an
upper bound on what is left to gain) is negligible, when a steepest-ascent step
gains nothing, or at the iteration limit or the deadline.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numba
import numpy as np

from ..estimators.dense import weights_grad_sum
from ..estimators.kernel import FAST, ndtr, pdf
from ..model.problem import Problem
from ..model.sets import Box
from .inputs import Outcome

__all__ = ["LOG_PRODUCT", "VIOLATION_SUM", "LOG_MEAN_WEIGHT", "AffineRows", "limits", "evaluate", "ascend", "clock"]

LOG_PRODUCT = 0       # sum_i log P(lo_i < Z < hi_i) over independent rows: Boole's smooth first stage
VIOLATION_SUM = 1     # minus sum_i (Phi(lo_i) + Phi(-hi_i)): Boole's bound minus 1
LOG_MEAN_WEIGHT = 2   # log of the mean prioritized weight over a fixed point set: the FTBU surrogate

_MEMORY = 10          # quasi-Newton pairs kept
_ARMIJO = 1e-4
_BACKTRACKS = 40
_LOG_SQRT2PI = 0.5 * math.log(2.0 * math.pi)
_EMPTY2 = np.zeros((0, 0))


@dataclass(frozen=True)
class AffineRows:
    """Bounds ``lo0 + G U``, ``hi0 + G U`` of the rows an objective integrates (U flattened), and for
    :data:`LOG_MEAN_WEIGHT` the factor ``L`` with its ``rank`` and the fixed points and their normal quantiles
    (C-contiguous)."""

    kind: int
    lo0: np.ndarray
    hi0: np.ndarray
    G: np.ndarray
    L: np.ndarray = field(default_factory=lambda: _EMPTY2)
    rank: int = 0
    points: np.ndarray = field(default_factory=lambda: _EMPTY2)
    normals: np.ndarray = field(default_factory=lambda: _EMPTY2)


@numba.njit(cache=True)
def _log_ndtr(x: float) -> float:
    """log Phi(x), accurate in both tails (asymptotic series below -30, where erfc underflows soon)."""
    if x > 6.0:
        return math.log1p(-ndtr(-x))
    if x > -30.0:
        return math.log(ndtr(x))
    r = 1.0 / (x * x)
    return -0.5 * x * x - math.log(-x) - _LOG_SQRT2PI + math.log1p(-r * (1.0 - 3.0 * r * (1.0 - 5.0 * r)))


@numba.njit(cache=True)
def _mills(x: float, log_cdf: float) -> float:
    """phi(x) / Phi(x) from log Phi(x) (finite for every finite x)."""
    return math.exp(-0.5 * x * x - _LOG_SQRT2PI - log_cdf)


@numba.njit(cache=True, fastmath=FAST)
def _evaluate(kind: int, x: np.ndarray, lo0: np.ndarray, hi0: np.ndarray, G: np.ndarray, L: np.ndarray, rank: int,
              pts: np.ndarray, normals: np.ndarray, g: np.ndarray) -> float:
    """The objective at ``x``; its gradient into ``g``."""
    R, P = G.shape
    lo = np.empty(R)
    hi = np.empty(R)
    for i in range(R):
        s = 0.0
        for p in range(P):
            s += G[i, p] * x[p]
        lo[i] = lo0[i] + s
        hi[i] = hi0[i] + s
    for p in range(P):
        g[p] = 0.0
    if kind == LOG_MEAN_WEIGHT:
        w, gs = weights_grad_sum(L, lo, hi, rank, G, pts, normals)
        total = w.sum()
        if not total > 0.0:
            return -1e300
        for p in range(P):
            g[p] = gs[p] / total
        return math.log(total / w.size)
    value = 0.0
    for i in range(R):
        a = lo[i]
        b = hi[i]
        if kind == LOG_PRODUCT:
            # log Phi(-a) + log Phi(b): the row's mass if its two sides were independent
            d = 0.0
            if a > -math.inf:
                la = _log_ndtr(-a)
                value += la
                d -= _mills(-a, la)
            if b < math.inf:
                lb = _log_ndtr(b)
                value += lb
                d += _mills(b, lb)
        else:
            value -= ndtr(a) + ndtr(-b)
            d = pdf(b) - pdf(a)
        if d != 0.0:
            for p in range(P):
                g[p] += d * G[i, p]
    return value


@numba.njit(cache=True)
def clock() -> float:
    """``time.perf_counter()`` inside compiled code (an object-mode block: compiled at its first call in a
    process, never cached; :func:`worker.tasks.initialize` makes that call)."""
    with numba.objmode(t="float64"):
        t = time.perf_counter()
    return t


@numba.njit(cache=True)
def _fw_gap(x: np.ndarray, g: np.ndarray, xl: np.ndarray, xu: np.ndarray) -> float:
    """max over the box of g . (v - x): for a concave function, a bound on what is left to gain."""
    gap = 0.0
    for p in range(x.size):
        if g[p] > 0.0:
            gap += g[p] * (xu[p] - x[p])
        elif g[p] < 0.0:
            gap += g[p] * (xl[p] - x[p])
    return max(gap, 0.0)


@numba.njit(cache=True)
def _negligible(f: float, gap: float, tol: float, in_probability: bool) -> bool:
    if not gap < math.inf:
        return False
    if in_probability:     # f is a log-probability: the gain's size in probability
        return math.exp(f) * math.expm1(gap) <= tol
    return gap <= tol


@numba.njit(cache=True, fastmath=FAST)
def _direction(g: np.ndarray, free: np.ndarray, S: np.ndarray, Y: np.ndarray, count: int, head: int,
               d: np.ndarray) -> None:
    """d = H g on the free variables (L-BFGS two-loop recursion over the stored pairs restricted to
    them), 0 on the held ones.  Ascent form: H approximates minus the inverse Hessian."""
    P = g.size
    mem = S.shape[0]
    alpha = np.empty(mem)
    for p in range(P):
        d[p] = g[p] if free[p] else 0.0
    order = np.empty(count, dtype=np.int64)
    for t in range(count):
        order[t] = (head - 1 - t) % mem          # newest first
    rho = np.empty(count)
    for t in range(count):
        j = order[t]
        sy = 0.0
        for p in range(P):
            if free[p]:
                sy += S[j, p] * Y[j, p]
        rho[t] = 1.0 / sy if sy > 0.0 else 0.0
    for t in range(count):
        j = order[t]
        a = 0.0
        for p in range(P):
            if free[p]:
                a += S[j, p] * d[p]
        a *= rho[t]
        alpha[t] = a
        for p in range(P):
            if free[p]:
                d[p] -= a * Y[j, p]
    if count > 0:
        j = order[0]
        sy = 0.0
        yy = 0.0
        for p in range(P):
            if free[p]:
                sy += S[j, p] * Y[j, p]
                yy += Y[j, p] * Y[j, p]
        gamma = sy / yy if yy > 0.0 and sy > 0.0 else 1.0
        for p in range(P):
            d[p] *= gamma
    for t in range(count - 1, -1, -1):
        j = order[t]
        b = 0.0
        for p in range(P):
            if free[p]:
                b += Y[j, p] * d[p]
        b *= rho[t]
        for p in range(P):
            if free[p]:
                d[p] += (alpha[t] - b) * S[j, p]


@numba.njit(cache=True, fastmath=FAST)
def _ascend(kind: int, x0: np.ndarray, xl: np.ndarray, xu: np.ndarray, lo0: np.ndarray, hi0: np.ndarray,
            G: np.ndarray, L: np.ndarray, rank: int, pts: np.ndarray, normals: np.ndarray, max_iter: int, tol: float,
            in_probability: bool, deadline: float,
            check_every: int) -> tuple[np.ndarray, float, int, bool, bool, int]:
    """Maximize ``_evaluate(kind, ...)`` over ``xl <= x <= xu`` from ``x0``: (x, f, iterations, converged,
    timed_out, evaluations).  Minimization of -f internally (y pairs of the ascent form are -y)."""
    P = x0.size
    x = np.minimum(np.maximum(x0, xl), xu)
    g = np.empty(P)
    f = _evaluate(kind, x, lo0, hi0, G, L, rank, pts, normals, g)
    evals = 1
    S = np.zeros((_MEMORY, P))
    Y = np.zeros((_MEMORY, P))
    count = 0
    head = 0
    free = np.empty(P, dtype=np.bool_)
    d = np.empty(P)
    xn = np.empty(P)
    gn = np.empty(P)
    converged = False
    timed_out = False
    it = 0
    while it < max_iter:
        if not f > -1e300:            # no sample survived: no gradient to follow
            break
        if _negligible(f, _fw_gap(x, g, xl, xu), tol, in_probability):
            converged = True
            break
        if it % check_every == 0 and clock() > deadline:
            timed_out = True
            break
        gnorm = 0.0
        for p in range(P):
            # held: at a bound with the gradient pushing out of the box
            free[p] = not ((x[p] <= xl[p] and g[p] < 0.0) or (x[p] >= xu[p] and g[p] > 0.0))
            if free[p]:
                gnorm += abs(g[p])
        if not gnorm > 0.0:
            converged = True          # a stationary point of the box (the gap is 0 up to rounding)
            break
        _direction(g, free, S, Y, count, head, d)
        slope = 0.0
        for p in range(P):
            slope += g[p] * d[p]
        if not slope > 0.0 or count == 0:     # not an ascent direction (or no curvature yet): steepest
            count = 0
            for p in range(P):
                d[p] = g[p] if free[p] else 0.0
            t = min(1.0, 1.0 / gnorm)
        else:
            t = 1.0
        accepted = False
        for _ in range(_BACKTRACKS):
            gain = 0.0
            for p in range(P):
                xn[p] = min(max(x[p] + t * d[p], xl[p]), xu[p])
                gain += g[p] * (xn[p] - x[p])
            if not gain > 0.0:
                break
            fn = _evaluate(kind, xn, lo0, hi0, G, L, rank, pts, normals, gn)
            evals += 1
            if fn >= f + _ARMIJO * gain and np.isfinite(fn):
                accepted = True
                break
            t *= 0.25 if fn < f else 0.5
        if not accepted:
            if count == 0:
                converged = _negligible(f, _fw_gap(x, g, xl, xu), tol, in_probability)
                break
            count = 0                 # the curvature model misled: drop it and try steepest ascent
            continue
        sy = 0.0
        for p in range(P):
            S[head, p] = xn[p] - x[p]
            Y[head, p] = g[p] - gn[p]     # minus the change of the ascent gradient
            sy += S[head, p] * Y[head, p]
        if sy > 1e-300:
            head = (head + 1) % _MEMORY
            count = min(count + 1, _MEMORY)
        for p in range(P):
            x[p] = xn[p]
            g[p] = gn[p]
        f = fn
        it += 1
    return x, f, it, converged, timed_out, evals


def limits(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """The box input set over the horizon as (lower, upper), each N x m."""
    s = problem.input_set
    assert isinstance(s, Box)
    return np.tile(s.lower, (problem.horizon, 1)), np.tile(s.upper, (problem.horizon, 1))


def evaluate(rows: AffineRows, U: np.ndarray) -> tuple[float, np.ndarray]:
    """The objective of ``rows`` and its gradient (U flattened) at the plan ``U``."""
    g = np.empty(rows.G.shape[1])
    f = _evaluate(rows.kind, np.ascontiguousarray(U, dtype=float).ravel(), rows.lo0, rows.hi0, rows.G, rows.L,
                  rows.rank, rows.points, rows.normals, g)
    return float(f), g


def ascend(rows: AffineRows, U0: np.ndarray, lower: np.ndarray, upper: np.ndarray, max_iter: int,
           deadline: float, tol: float, in_probability: bool) -> Outcome:
    """Maximize the objective of ``rows`` over the box ``lower <= U <= upper`` (N x m bounds) from ``U0``.

    Stops when the Frank-Wolfe gap is at most ``tol`` (or, ``in_probability``, when the gain it allows
    moves exp(value) by at most ``tol``).  The plan returned is clipped into the box, exactly feasible.
    """
    shape = U0.shape
    cheap = rows.kind != LOG_MEAN_WEIGHT
    x, f, it, converged, timed_out, _ = _ascend(
        rows.kind, np.ascontiguousarray(U0, dtype=float).ravel(), np.ascontiguousarray(lower, dtype=float).ravel(),
        np.ascontiguousarray(upper, dtype=float).ravel(), rows.lo0, rows.hi0, rows.G, rows.L, rows.rank, rows.points,
        rows.normals, max(int(max_iter), 0),
        float(tol), in_probability, float(deadline), 16 if cheap else 1)
    return Outcome(x.reshape(shape), float(f), int(it), bool(converged), bool(timed_out))
