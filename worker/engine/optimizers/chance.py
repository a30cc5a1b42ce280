"""Boole's (chance-constrained) analytic lower bound and its maximizer.

    r(x0, U) >= 1 - sum_i [ Phi((lo_i - c_i^T m_k)/s_i) + Phi((c_i^T m_k - hi_i)/s_i) ]

over all interval rows i of all steps k, with m_k = E[x_k] affine in (x0, U)
and s_i the standard deviation of c_i^T x_k.  No sampling error: the bound
holds exactly.  It is a method of its own and FTBU's warm start.

When the violation probabilities add up to more than 1 the bound is 0 for
every plan and its maximizer says little; :func:`max_margin_plan` is then a
second start: the plan whose worst row is the most standard deviations inside
its interval (a linear program).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import log_ndtr, ndtr

from ..model.problem import Problem
from ..model.sets import Box, Polytope
from ..support import stop
from ..support.precompute import Precomputed
from .box import LOG_PRODUCT, VIOLATION_SUM, AffineRows, ascend
from .inputs import Outcome, interior_point, make_feasible, maximize
from .lp import maximize_linear

__all__ = ["boole_bound", "maximize_boole", "max_margin_plan"]

_SMOOTH_STD = 1e-9   # stand-in for a zero std while optimizing (the bound itself uses the exact indicator)
_MAX_MARGIN = 40.0   # normalized margins beyond this change nothing in double precision (Phi(-40) ~ 4e-350)
_PRODUCT_TOL = 1e-6  # the first stage only starts the second: its log-product to this (the gap bounds the rest)
_SUM_TOL = 1e-7      # the second stage to this in probability (below any tolerance, which is at least 1e-5)


def _margins(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Mean of every stacked row's constrained quantity c_i^T x_k."""
    r = pre.rows
    return r.x0_map @ x0 + r.U_map @ U.ravel() + r.const


def boole_bound(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> float:
    """``max(0, 1 - sum of marginal violation probabilities)``, exact for zero-variance rows."""
    r = pre.rows
    cm = _margins(pre, x0, U)
    det = r.std == 0.0
    s = np.where(det, 1.0, r.std)
    with np.errstate(invalid="ignore"):
        v = np.where(det, ((cm < r.lo) | (cm > r.hi)).astype(float), ndtr((r.lo - cm) / s) + ndtr((cm - r.hi) / s))
    total = float(v.sum())
    if total == 0.0:
        return 1.0 if not np.any(r.std > 0.0) else float(np.nextafter(1.0, 0.0))
    # round down: 1 - total is not exact in floating point, and a bound must not round up
    return max(0.0, float(np.nextafter(1.0 - total * (1.0 + 1e-12), 0.0)))


def _objective(pre: Precomputed, x0: np.ndarray, U: np.ndarray, log_product: bool) -> tuple[float, np.ndarray]:
    """Smooth surrogate: sum log Phi(margins) (log_product) or minus Boole's violation sum."""
    r = pre.rows
    cm = _margins(pre, x0, U)
    s = np.maximum(r.std, _SMOOTH_STD)
    a = (cm - r.lo) / s      # margin to the lower side (inf when unbounded)
    b = (r.hi - cm) / s
    fin_a, fin_b = np.isfinite(a), np.isfinite(b)
    a0, b0 = np.where(fin_a, a, 0.0), np.where(fin_b, b, 0.0)
    if log_product:
        la, lb = log_ndtr(a), log_ndtr(b)
        value = float(la.sum() + lb.sum())
        # d/dcm log Phi(a) = phi(a)/Phi(a)/s ; d/dcm log Phi(b) = -phi(b)/Phi(b)/s (ratios in log space)
        ra = np.where(fin_a, np.exp(-0.5 * a0 * a0 - np.where(fin_a, la, 0.0)), 0.0)
        rb = np.where(fin_b, np.exp(-0.5 * b0 * b0 - np.where(fin_b, lb, 0.0)), 0.0)
        dcm = (ra - rb) / (np.sqrt(2 * np.pi) * s)
    else:
        value = -float(ndtr(-a).sum() + ndtr(-b).sum())
        dcm = (np.where(fin_a, np.exp(-0.5 * a0 * a0), 0.0) - np.where(fin_b, np.exp(-0.5 * b0 * b0), 0.0)) / (
            np.sqrt(2 * np.pi) * s)
    return value, dcm @ r.U_map


def _standardized(pre: Precomputed) -> tuple[np.ndarray, np.ndarray]:
    """Each row's standard deviation (zeros smoothed) and -U_map / std: the rows in units of their spread."""
    s = np.maximum(pre.rows.std, _SMOOTH_STD)
    return s, np.ascontiguousarray(-pre.rows.U_map / s[:, None])


def _rows(pre: Precomputed, x0: np.ndarray, kind: int) -> AffineRows:
    """Boole's objectives in the compiled ascent's form: standardized bounds ``(lo - mean(U)) / s``."""
    r = pre.rows
    s, G = pre.derived("chance.standardized", lambda: _standardized(pre))
    base = r.x0_map @ np.asarray(x0, float) + r.const
    return AffineRows(kind, (r.lo - base) / s, (r.hi - base) / s, G)


def maximize_boole(problem: Problem, pre: Precomputed, x0: np.ndarray, deadline: float,
                   max_iter: int = 200, start: np.ndarray | None = None) -> tuple[Outcome, float]:
    """Inputs maximizing Boole's bound: first the log-product of marginals (always informative
    gradients, log-concave), then Boole's sum itself.  Returns (outcome, bound).

    A box input set takes the compiled ascent (:mod:`worker.engine.optimizers.box`), a polytope
    SLSQP.  ``start`` (N x m) warm-starts the ascent (e.g. the plan of a nearby initial state);
    the default is the input set's centre."""
    U0 = np.tile(interior_point(problem), (problem.horizon, 1)) if start is None else start
    s = problem.input_set
    if isinstance(s, Box):
        lower, upper = np.tile(s.lower, (problem.horizon, 1)), np.tile(s.upper, (problem.horizon, 1))
        first = ascend(_rows(pre, x0, LOG_PRODUCT), U0, lower, upper, max_iter, deadline, _PRODUCT_TOL, False)
        if first.timed_out:
            return first, boole_bound(pre, x0, first.U)
        second = ascend(_rows(pre, x0, VIOLATION_SUM), first.U, lower, upper, max_iter, deadline, _SUM_TOL, False)
    else:
        first = maximize(problem, lambda U: _objective(pre, x0, U, True), U0, max_iter, deadline)
        if first.timed_out:
            return first, boole_bound(pre, x0, first.U)
        second = maximize(problem, lambda U: _objective(pre, x0, U, False), first.U, max_iter, deadline)
    b1, b2 = boole_bound(pre, x0, first.U), boole_bound(pre, x0, second.U)
    # both 0: the violation sum (> 1) says nothing, the product of marginals still does
    if b2 >= b1 and b2 > 0.0:
        return second, b2
    return first, b1


def max_margin_plan(problem: Problem, pre: Precomputed, x0: np.ndarray,
                    deadline: float = math.inf) -> tuple[np.ndarray, float] | None:
    """The plan maximizing the smallest normalized margin and that margin, or None when no plan
    satisfies the noise-free rows (or the LP solver's time, until ``deadline``, ran out).

    Over U in U^N, maximize t subject to (hi_i - c_i^T m(U)) / s_i >= t and
    (c_i^T m(U) - lo_i) / s_i >= t for every interval row with s_i > 0 (noise-free
    rows must simply hold).  Unlike Boole's bound this stays informative when the
    violation probabilities sum to more than 1: it centres the mean trajectory in
    the tube, measured in standard deviations.  The plan returned satisfies the
    input constraints exactly.
    """
    r = pre.rows
    N, m = problem.horizon, problem.m
    base = r.x0_map @ np.asarray(x0, float) + r.const
    noisy = r.std > 0.0
    s = np.where(noisy, r.std, 1.0)
    t_col = noisy.astype(float)[:, None]
    blocks, rhs = [], []
    for sign, side, finite in ((1.0, r.hi, np.isfinite(r.hi)), (-1.0, r.lo, np.isfinite(r.lo))):
        # sign * (c^T m - side) / s + t <= 0 for the rows whose side is finite
        blocks.append(np.hstack([sign * r.U_map / s[:, None], t_col])[finite])
        rhs.append((sign * (side - base) / s)[finite])
    ins = problem.input_set
    if isinstance(ins, Polytope):
        blocks.append(np.hstack([np.kron(np.eye(N), ins.H), np.zeros((N * ins.H.shape[0], 1))]))
        rhs.append(np.tile(ins.g, N))
        lower, upper = np.full(N * m, -np.inf), np.full(N * m, np.inf)
    else:
        assert isinstance(ins, Box)
        lower, upper = np.tile(ins.lower, N), np.tile(ins.upper, N)
    gain = np.zeros(N * m + 1)
    gain[-1] = 1.0
    x = maximize_linear(gain, np.vstack(blocks), np.concatenate(rhs), np.append(lower, -_MAX_MARGIN),
                        np.append(upper, _MAX_MARGIN), max(stop.left(deadline), 1e-3))
    if x is None:
        return None
    return make_feasible(problem, x[:-1].reshape(N, m)), float(x[-1])
