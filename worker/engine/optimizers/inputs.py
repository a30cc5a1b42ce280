"""Input-sequence optimization over U^N and exact feasibility of the result.

One helper, :func:`maximize`, serves both the chance-constrained bound and
FTBU: L-BFGS-B for a box input set, SLSQP for an H-polytope.  Whatever the
solver returns is then made feasible *exactly* (clipping for a box, a pull
towards the Chebyshev centre for a polytope), so returned plans never violate
the input constraints by rounding.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog, minimize

from ..model.errors import InvalidProblem
from ..model.problem import Problem
from ..model.sets import Box, Polytope
from ..support import stop

__all__ = ["Outcome", "Negligible", "maximize", "frank_wolfe_gap", "box_bounds", "make_feasible", "interior_point"]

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


class _Converged(Exception):
    pass


Negligible = Callable[[float, float], bool]
"""``(value, possible gain) -> bool``: whether a further gain of the objective is not worth iterating for."""


def frank_wolfe_gap(problem: Problem, U: np.ndarray, grad: np.ndarray) -> float:
    """``max over V in U^N of grad . (V - U)``: for a concave objective, an upper bound on
    what is left to gain from the feasible plan ``U`` (the linearization is above the function).
    A box needs no solver; a polytope takes one LP over the stacked inputs."""
    N = problem.horizon
    s = problem.input_set
    g = np.asarray(grad, dtype=float).reshape(N, -1)
    if not np.isfinite(g).all():
        return float("inf")
    if isinstance(s, Box):
        with np.errstate(invalid="ignore"):
            up = np.where(g > 0.0, g * (s.upper - U), 0.0)
            down = np.where(g < 0.0, g * (s.lower - U), 0.0)
        return float(max(up.sum() + down.sum(), 0.0))
    assert isinstance(s, Polytope)
    res = linprog(-g.ravel(), A_ub=np.kron(np.eye(N), s.H), b_ub=np.tile(s.g, N),
                  bounds=[(None, None)] * g.size, method="highs")
    if res.status != 0:                   # unbounded direction (or a solver failure): nothing is certain
        return float("inf")
    return float(max(-res.fun - float(g.ravel() @ U.ravel()), 0.0))


def box_bounds(problem: Problem) -> list[tuple[float | None, float | None]]:
    """A box input set over the horizon as scipy's bounds, U flattened row-major (None: unbounded)."""
    s = problem.input_set
    assert isinstance(s, Box)
    N = problem.horizon
    return [(float(lo) if np.isfinite(lo) else None, float(hi) if np.isfinite(hi) else None)
            for lo, hi in zip(np.tile(s.lower, N), np.tile(s.upper, N), strict=True)]


def _solver_run(problem: Problem, neg: Callable[[np.ndarray], tuple[float, np.ndarray]], x0: np.ndarray,
                max_iter: int, ftol: float) -> tuple[np.ndarray, int, bool]:
    """One run of L-BFGS-B (box) or SLSQP (polytope): (x, iterations, scipy's success flag)."""
    N = problem.horizon
    s = problem.input_set
    if isinstance(s, Box):
        res = minimize(neg, x0, jac=True, method="L-BFGS-B", bounds=box_bounds(problem),
                       options={"maxiter": max_iter, "ftol": ftol, "gtol": 1e-7})
    else:
        H = np.kron(np.eye(N), s.H)
        g = np.tile(s.g, N)
        cons = {"type": "ineq", "fun": lambda x: g - H @ x, "jac": lambda x: -H}
        res = minimize(neg, x0, jac=True, method="SLSQP", constraints=[cons],
                       options={"maxiter": max_iter, "ftol": ftol})
    # nit is absent when every variable is fixed (lower == upper): nothing to iterate on
    return res.x, int(res.get("nit", 0)), bool(res.success)


_TIGHT_FTOL = 1e-13   # with a stopping rule, scipy's own relative-reduction test must not stop first
_MAX_ROUNDS = 8       # solver restarts (each resets the quasi-Newton model) while the rule is unmet


def maximize(problem: Problem, fun: Objective, U0: np.ndarray, max_iter: int, deadline: float,
             ftol: float = 1e-9, negligible: Negligible | None = None) -> Outcome:
    """Maximize ``fun`` (value, gradient w.r.t. U flattened) over U in U^N from ``U0``.

    Without ``negligible`` this is one solver run with scipy's ``ftol``.  With it, the
    stopping rule is on what is left to gain: iterate until ``negligible(value, gap)``
    holds for the Frank-Wolfe gap at a feasible iterate (an upper bound on the remaining
    gain of a concave objective), restarting the solver when it stops on its own
    per-iteration tests (which stop early on flat, ill-conditioned objectives), until a
    round gains nothing worth having or ``max_iter`` iterations are spent.
    """
    N, m = problem.horizon, problem.m
    best: dict[str, Any] = {"f": -np.inf, "x": make_feasible(problem, U0).ravel(), "g": None}
    check_each = negligible is not None and isinstance(problem.input_set, Box)   # the gap is free for a box

    def keep(f: float, xf: np.ndarray, g: np.ndarray) -> None:
        if np.isfinite(f) and f > best["f"] and problem.input_feasible(xf.reshape(N, m)):
            best["f"], best["x"], best["g"] = f, xf.copy(), g.copy()
            if check_each and negligible is not None and negligible(f, frank_wolfe_gap(problem, xf.reshape(N, m), g)):
                raise _Converged

    def neg(xf: np.ndarray) -> tuple[float, np.ndarray]:
        if stop.past(deadline):
            raise _Deadline
        f, g = fun(xf.reshape(N, m))
        g = np.asarray(g, dtype=float).ravel()
        keep(f, xf, g)
        return -f, -g

    iterations, converged, timed_out = 0, False, False
    try:
        for _ in range(_MAX_ROUNDS if negligible is not None else 1):
            start = best["f"]
            x, nit, success = _solver_run(problem, neg, best["x"].copy(), max(max_iter - iterations, 1),
                                          ftol if negligible is None else _TIGHT_FTOL)
            iterations += nit
            final = make_feasible(problem, x.reshape(N, m)).ravel()
            f_final, g_final = fun(final.reshape(N, m))
            keep(f_final, final, np.asarray(g_final, dtype=float).ravel())
            if negligible is None:
                converged = success
                break
            gap = np.inf if best["g"] is None else frank_wolfe_gap(problem, best["x"].reshape(N, m), best["g"])
            converged = bool(negligible(best["f"], gap))
            stalled = not best["f"] > start or negligible(best["f"], best["f"] - start)
            if converged or stalled or iterations >= max_iter:
                break
    except _Converged:
        converged = True
    except _Deadline:
        timed_out = True
    return Outcome(make_feasible(problem, best["x"].reshape(N, m)), float(best["f"]), iterations, converged,
                   timed_out)
