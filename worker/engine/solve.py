"""The front door: ``solve(problem, x0, method, options) -> SolveResult``."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from .model.belief import Belief, initial_states
from .model.errors import InvalidProblem
from .model.problem import Options, Problem, SolveResult, Timing
from .support.batch import Plans

if TYPE_CHECKING:
    from .methods.affine import Given

METHODS = ("ftbu", "chance", "dp", "affine")

Progress = Callable[[float], None]


def solve(problem: Problem, x0: Any, method: str = "ftbu", options: Options | None = None,
          input_sequence: np.ndarray | None = None, progress: Progress | None = None,
          input_sequences: np.ndarray | None = None, policy: Given | None = None) -> SolveResult:
    """Solve ``problem`` for one initial state (shape (n,)) or a batch (shape (B, n)).

    An initial state may also be a Gaussian belief (a :class:`~worker.engine.model.belief.Belief` or
    ``{"mean", "cov"}``, or a list of them; methods ftbu and chance): the probability is then over
    x0 and the disturbance together, x0 in the safe set included.
    ``method`` is ``"ftbu"`` (certified Fourier-transform-based underapproximation),
    ``"chance"`` (Boole's analytic bound), ``"dp"`` (grid dynamic programming) or ``"affine"``
    (a certified affine disturbance-feedback policy, Gaussian disturbances).
    With ``input_sequence`` (N x m) the given plan is certified instead of optimized; with
    ``input_sequences`` (K x N x m, one x0) each candidate plan is, one result per candidate
    (``candidate`` = its index), each at confidence ``1 - (1 - c) / K`` when ``options.simultaneous``
    so that the best of them keeps confidence c; with ``policy`` (method ``affine``: a
    :class:`~worker.engine.methods.affine.Policy` or ``Tracking``) the given closed-loop policy.
    ``progress`` is called with the fraction of initial states (candidates) done.
    """
    options = options or Options()
    if method not in METHODS:
        raise InvalidProblem("method", f"must be one of {', '.join(METHODS)}")
    x0s = initial_states(x0, problem.n)
    if method in ("dp", "affine") and any(isinstance(x, Belief) for x in x0s):
        raise InvalidProblem("x0", f"method {method} takes point initial states; a belief ({{mean, cov}}) is for "
                             "methods ftbu and chance")
    given: Plans = None
    if input_sequence is not None:
        given = _plan("input_sequence", input_sequence, problem)
    if input_sequences is not None:
        if input_sequence is not None:
            raise InvalidProblem("input_sequences", "give input_sequence or input_sequences, not both")
        if len(x0s) != 1:
            raise InvalidProblem("x0", "candidate plans (input_sequences) are for one initial state")
        plans = [_plan(f"input_sequences[{i}]", U, problem) for i, U in enumerate(input_sequences)]
        if not plans:
            raise InvalidProblem("input_sequences", "expected at least one plan")
        x0s, given = x0s * len(plans), plans
        if options.simultaneous and len(plans) > 1:
            options = dataclasses.replace(options, confidence=1.0 - (1.0 - options.confidence) / len(plans))
    if given is not None and method in ("dp", "affine"):
        raise InvalidProblem("input_sequence" if input_sequence is not None else "input_sequences",
                             f"only for methods ftbu and chance ({method} computes a policy)")
    if policy is not None and method != "affine":
        raise InvalidProblem("policy", "only for method affine (a closed-loop policy to certify)")
    t0 = time.perf_counter()
    if method == "dp":
        from .methods.dp import solve_dp
        results, grid, hit, pre_s = solve_dp(problem, np.array(x0s), options, progress)
        timing = Timing(precompute_s=pre_s)
    elif method == "affine":
        from .methods.affine import solve_affine
        results, hit, pre_s = solve_affine(problem, np.array(x0s), options, progress, policy)
        grid = None
        timing = Timing(precompute_s=pre_s)
    else:
        from .methods.ftbu import solve_open_loop
        results, hit, pre_s = solve_open_loop(problem, x0s, method, options, given, progress)
        grid = None
        timing = Timing(precompute_s=pre_s)
    if input_sequences is not None:
        for i, r in enumerate(results):
            r.candidate = i
    timing.total_s = time.perf_counter() - t0
    timing.solve_s = timing.total_s - timing.precompute_s
    return SolveResult(method=method, results=results, timing=timing, cache_hit=hit,
                       cache_key=problem.key(), grid=grid)


def _plan(loc: str, value: Any, problem: Problem) -> np.ndarray:
    """A given plan as an N x m array inside the input set, or :class:`InvalidProblem` naming ``loc``."""
    U = np.asarray(value, dtype=float)
    if U.shape != (problem.horizon, problem.m):
        raise InvalidProblem(loc, f"expected {problem.horizon} rows of {problem.m} inputs")
    if not np.isfinite(U).all():
        raise InvalidProblem(loc, "entries must be finite")
    if not problem.input_feasible(U):
        raise InvalidProblem(loc, "violates the input set")
    return U
