"""Input-sequence optimization over U^N and exact feasibility of the result.

One helper, :func:`maximize`, serves both the chance-constrained bound and
FTBU: L-BFGS-B for a box input set, SLSQP for an H-polytope.  Whatever the
solver returns is then made feasible *exactly* (clipping for a box, a pull
towards the Chebyshev centre for a polytope), so returned plans never violate
the input constraints by rounding.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog, minimize

from .errors import InvalidProblem
from .problem import Problem
from .sets import Box, Polytope

__all__ = ["Outcome", "maximize", "make_feasible", "interior_point"]

Objective = Callable[[np.ndarray], tuple[float, np.ndarray]]


@dataclass
class Outcome:
    U: np.ndarray          # N x m, exactly feasible
    value: float           # objective at U (the function maximized)
    iterations: int
    converged: bool
    timed_out: bool


def interior_point(problem: Problem) -> np.ndarray:
    """A point of the input set: the box centre (finite parts) or the Chebyshev centre."""
    s = problem.input_set
    if isinstance(s, Box):
        lo = np.where(np.isfinite(s.lower), s.lower, np.minimum(s.upper, 0.0))
        hi = np.where(np.isfinite(s.upper), s.upper, np.maximum(s.lower, 0.0))
        mid = np.where(np.isfinite(s.lower) & np.isfinite(s.upper), 0.5 * (s.lower + s.upper),
                       np.clip(0.0, lo, hi))
        return mid
    assert isinstance(s, Polytope)
    norms = np.linalg.norm(s.H, axis=1)
    m = s.dim
    c = np.zeros(m + 1)
    c[-1] = -1.0
    res = linprog(c, A_ub=np.hstack([s.H, norms[:, None]]), b_ub=s.g,
                  bounds=[(None, None)] * m + [(0, 1e6)], method="highs")
    if res.status != 0:
        res = linprog(np.zeros(m), A_ub=s.H, b_ub=s.g, bounds=[(None, None)] * m, method="highs")
    return np.asarray(res.x[:m], dtype=float)


def make_feasible(problem: Problem, U: np.ndarray) -> np.ndarray:
    """``U`` moved into the input set so that every constraint holds exactly."""
    s = problem.input_set
    if isinstance(s, Box):
        return np.clip(U, s.lower, s.upper)
    if problem.input_feasible(U):
        return U
    centre = interior_point(problem)
    if not problem.input_feasible(centre[None, :]):
        raise InvalidProblem("input_set", "could not find a strictly feasible input")
    lo, hi = 0.0, 1.0                        # largest step from the centre that stays feasible
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if problem.input_feasible(centre + mid * (U - centre)):
            lo = mid
        else:
            hi = mid
    return centre + lo * (U - centre)


class _Deadline(Exception):
    pass


def maximize(problem: Problem, fun: Objective, U0: np.ndarray, max_iter: int, deadline: float,
             ftol: float = 1e-9) -> Outcome:
    """Maximize ``fun`` (value, gradient w.r.t. U flattened) over U in U^N from ``U0``."""
    N, m = problem.horizon, problem.m
    best: dict[str, Any] = {"f": -np.inf, "x": make_feasible(problem, U0).ravel()}
    timed_out = False

    def neg(xf: np.ndarray) -> tuple[float, np.ndarray]:
        if time.perf_counter() > deadline:
            raise _Deadline
        f, g = fun(xf.reshape(N, m))
        if np.isfinite(f) and f > best["f"] and problem.input_feasible(xf.reshape(N, m)):
            best["f"], best["x"] = f, xf.copy()
        return -f, -np.asarray(g, dtype=float).ravel()

    s = problem.input_set
    x0 = best["x"].copy()
    try:
        if isinstance(s, Box):
            bounds = [(lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
                      for lo, hi in zip(np.tile(s.lower, N), np.tile(s.upper, N), strict=True)]
            res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                           options={"maxiter": max_iter, "ftol": ftol, "gtol": 1e-7})
        else:
            H = np.kron(np.eye(N), s.H)
            g = np.tile(s.g, N)
            cons = {"type": "ineq", "fun": lambda x: g - H @ x, "jac": lambda x: -H}
            res = minimize(neg, x0, jac=True, method="SLSQP", constraints=[cons],
                           options={"maxiter": max_iter, "ftol": ftol})
        # nit is absent when every variable is fixed (lower == upper): nothing to iterate on
        iterations, converged = int(res.get("nit", 0)), bool(res.success)
        final = make_feasible(problem, res.x.reshape(N, m))
    except _Deadline:
        iterations, converged, timed_out = -1, False, True
        final = best["x"].reshape(N, m)
    if not timed_out:
        f_final, _ = fun(final)
        if f_final >= best["f"]:
            return Outcome(final, float(f_final), iterations, converged, False)
    return Outcome(make_feasible(problem, best["x"].reshape(N, m)), float(best["f"]), iterations, converged,
                   timed_out)
