"""Boole's (chance-constrained) analytic lower bound and its maximizer.

    r(x0, U) >= 1 - sum_i [ Phi((lo_i - c_i^T m_k)/s_i) + Phi((c_i^T m_k - hi_i)/s_i) ]

over all interval rows i of all steps k, with m_k = E[x_k] affine in (x0, U)
and s_i the standard deviation of c_i^T x_k.  No sampling error: the bound
holds exactly.  It is a method of its own and FTBU's warm start.
"""

from __future__ import annotations

import numpy as np
from scipy.special import log_ndtr, ndtr

from .inputs import Outcome, interior_point, maximize
from .precompute import Precomputed
from .problem import Problem

__all__ = ["boole_bound", "maximize_boole"]

_SMOOTH_STD = 1e-9   # stand-in for a zero std while optimizing (the bound itself uses the exact indicator)


def _margins(pre: Precomputed, x0: np.ndarray, U: np.ndarray):
    """Per step: (standardized lower margin, upper margin, d mean/dU rows, std)."""
    Uf = U.ravel()
    for k, st in enumerate(pre.steps):
        mean = pre.mean_x0[k] @ x0 + pre.mean_U[k] @ Uf + pre.mean_c[k]
        C = st.intervals.C
        cm = C @ mean
        s = pre.row_std[k]
        yield k, cm, st.intervals.lo, st.intervals.hi, s, C @ pre.mean_U[k]


def boole_bound(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> float:
    """``max(0, 1 - sum of marginal violation probabilities)``, exact for zero-variance rows."""
    total = 0.0
    for _, cm, lo, hi, s, _ in _margins(pre, x0, U):
        det = s == 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            z_lo = np.where(det, 0.0, (lo - cm) / np.where(det, 1.0, s))
            z_hi = np.where(det, 0.0, (cm - hi) / np.where(det, 1.0, s))
        v = np.where(det, ((cm < lo) | (cm > hi)).astype(float), ndtr(z_lo) + ndtr(z_hi))
        total += float(v.sum())
    return max(0.0, 1.0 - total)


def _objective(pre: Precomputed, x0: np.ndarray, U: np.ndarray, log_product: bool) -> tuple[float, np.ndarray]:
    """Smooth surrogate: sum log Phi(margins) (log_product) or minus Boole's violation sum."""
    value = 0.0
    grad = np.zeros(U.size)
    for _, cm, lo, hi, s, dm in _margins(pre, x0, U):
        s = np.maximum(s, _SMOOTH_STD)
        a = (cm - lo) / s      # margin to the lower side (inf when unbounded)
        b = (hi - cm) / s
        if log_product:
            la, lb = log_ndtr(a), log_ndtr(b)
            value += float(la.sum() + lb.sum())
            # d/dcm log Phi(a) = phi(a)/Phi(a)/s ; d/dcm log Phi(b) = -phi(b)/Phi(b)/s
            ra = np.where(np.isfinite(a), np.exp(-0.5 * a * a - la) / np.sqrt(2 * np.pi), 0.0)
            rb = np.where(np.isfinite(b), np.exp(-0.5 * b * b - lb) / np.sqrt(2 * np.pi), 0.0)
            dcm = (ra - rb) / s
        else:
            value -= float(ndtr(-a).sum() + ndtr(-b).sum())
            fa = np.where(np.isfinite(a), np.exp(-0.5 * a * a) / np.sqrt(2 * np.pi), 0.0)
            fb = np.where(np.isfinite(b), np.exp(-0.5 * b * b) / np.sqrt(2 * np.pi), 0.0)
            dcm = (fa - fb) / s
        grad += dcm @ dm
    return value, grad


def maximize_boole(problem: Problem, pre: Precomputed, x0: np.ndarray, deadline: float,
                   max_iter: int = 200) -> tuple[Outcome, float]:
    """Inputs maximizing Boole's bound: first the log-product of marginals (always informative
    gradients, log-concave), then Boole's sum itself.  Returns (outcome, bound)."""
    U0 = np.tile(interior_point(problem), (problem.horizon, 1))
    first = maximize(problem, lambda U: _objective(pre, x0, U, True), U0, max_iter, deadline)
    if first.timed_out:
        return first, boole_bound(pre, x0, first.U)
    second = maximize(problem, lambda U: _objective(pre, x0, U, False), first.U, max_iter, deadline)
    b1, b2 = boole_bound(pre, x0, first.U), boole_bound(pre, x0, second.U)
    if b2 >= b1:
        return second, b2
    return first, b1
