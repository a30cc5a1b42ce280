"""The front door: ``solve(problem, x0, method, options) -> SolveResult``."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from .model.errors import InvalidProblem
from .model.problem import Options, Problem, SolveResult, Timing

if TYPE_CHECKING:
    from .methods.affine import Given

METHODS = ("ftbu", "chance", "dp", "affine")

Progress = Callable[[float], None]


def solve(problem: Problem, x0: np.ndarray, method: str = "ftbu", options: Options | None = None,
          input_sequence: np.ndarray | None = None, progress: Progress | None = None,
          policy: Given | None = None) -> SolveResult:
    """Solve ``problem`` for one initial state (shape (n,)) or a batch (shape (B, n)).

    ``method`` is ``"ftbu"`` (certified Fourier-transform-based underapproximation),
    ``"chance"`` (Boole's analytic bound), ``"dp"`` (grid dynamic programming) or ``"affine"``
    (a certified affine disturbance-feedback policy, Gaussian disturbances).
    With ``input_sequence`` (N x m) the given plan is certified instead of optimized; with ``policy``
    (method ``affine``: a :class:`~worker.engine.methods.affine.Policy` or ``Tracking``) the given
    closed-loop policy.
    ``progress`` is called with the fraction of initial states done.
    """
    options = options or Options()
    if method not in METHODS:
        raise InvalidProblem("method", f"must be one of {', '.join(METHODS)}")
    x0s = np.atleast_2d(np.asarray(x0, dtype=float))
    if x0s.ndim != 2 or x0s.shape[1] != problem.n:
        raise InvalidProblem("x0", f"expected vectors of length {problem.n}")
    if not np.isfinite(x0s).all():
        raise InvalidProblem("x0", "entries must be finite")
    if input_sequence is not None:
        U = np.asarray(input_sequence, dtype=float)
        if U.shape != (problem.horizon, problem.m):
            raise InvalidProblem("input_sequence", f"expected {problem.horizon} rows of {problem.m} inputs")
        if not problem.input_feasible(U):
            raise InvalidProblem("input_sequence", "violates the input set")
        input_sequence = U
    if policy is not None and method != "affine":
        raise InvalidProblem("policy", "only for method affine (a closed-loop policy to certify)")
    t0 = time.perf_counter()
    if method == "dp":
        from .methods.dp import solve_dp
        results, grid, hit, pre_s = solve_dp(problem, x0s, options, progress)
        timing = Timing(precompute_s=pre_s)
    elif method == "affine":
        if input_sequence is not None:
            raise InvalidProblem("input_sequence", "only for methods ftbu and chance (affine computes a policy)")
        from .methods.affine import solve_affine
        results, hit, pre_s = solve_affine(problem, x0s, options, progress, policy)
        grid = None
        timing = Timing(precompute_s=pre_s)
    else:
        from .methods.ftbu import solve_open_loop
        results, hit, pre_s = solve_open_loop(problem, x0s, method, options, input_sequence, progress)
        grid = None
        timing = Timing(precompute_s=pre_s)
    timing.total_s = time.perf_counter() - t0
    timing.solve_s = timing.total_s - timing.precompute_s
    return SolveResult(method=method, results=results, timing=timing, cache_hit=hit,
                       cache_key=problem.key(), grid=grid)
