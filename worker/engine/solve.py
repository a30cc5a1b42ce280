"""The front door: ``solve(problem, x0, method, options) -> SolveResult``.

The method is looked up in the registry (:mod:`worker.engine.methods`); this module checks what
every method needs (the initial states, the options, the disturbance, a given input sequence)
once, in :func:`check`, and dispatches.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .methods import DEFAULT, get, names
from .methods.registry import Method, check_options
from .model.errors import InvalidProblem
from .model.problem import Options, Problem, SolveResult, Timing

__all__ = ["METHODS", "check", "check_input_sequence", "check_x0", "solve"]

METHODS = names()
"""The registered method names, the default first."""

Progress = Callable[[float], None]


def check_x0(x0: Any, n: int) -> np.ndarray:
    """One initial state (n numbers) or a batch (rows of n) as a (B, n) array; :class:`InvalidProblem` naming
    ``x0`` (or the bad row ``x0[i]``) otherwise."""
    rows: Sequence[Any] = x0 if len(x0) and np.ndim(x0[0]) == 1 else [x0]
    for i, row in enumerate(rows):
        if np.ndim(row) != 1 or len(row) != n:
            loc = f"x0[{i}]" if rows is x0 else "x0"
            raise InvalidProblem(loc, f"expected {n} entries (n), got {len(row) if np.ndim(row) == 1 else row!r}")
    x0s = np.atleast_2d(np.asarray(rows, dtype=float))
    if not np.isfinite(x0s).all():
        raise InvalidProblem("x0", "entries must be finite")
    return x0s


def check_input_sequence(method: Method, U: Any, horizon: int, m: int) -> np.ndarray:
    """A given plan: allowed for ``method``, ``horizon`` rows of ``m`` inputs; :class:`InvalidProblem` otherwise.
    (Whether it lies in the input set needs the built set: :meth:`Problem.input_feasible`.)"""
    why = method.input_sequence_error()
    if why is not None:
        raise InvalidProblem("input_sequence", why)
    if len(U) != horizon:
        raise InvalidProblem("input_sequence", f"expected {horizon} rows (the horizon), got {len(U)}")
    for k, row in enumerate(U):
        if np.ndim(row) != 1 or len(row) != m:
            raise InvalidProblem(f"input_sequence[{k}]", f"expected {m} inputs (m), got {np.size(row)}")
    return np.asarray(U, dtype=float)


def check(problem: Problem, method: Method, options: Options, given: Sequence[str] | None = None) -> None:
    """What ``method`` asks of the problem and the options (:class:`InvalidProblem` naming the field):
    valid options, none it does not read, a disturbance it supports."""
    check_options(options, method.options, f"method {method.name!r}", given)
    why = method.disturbance_error(problem.system.disturbance.type)
    if why is not None:
        raise InvalidProblem("method", why)


def solve(problem: Problem, x0: np.ndarray, method: str = DEFAULT, options: Options | None = None,
          input_sequence: np.ndarray | None = None, progress: Progress | None = None) -> SolveResult:
    """Solve ``problem`` for one initial state (shape (n,)) or a batch (shape (B, n)).

    ``method`` is a registered method's name (:data:`METHODS`: ``"ftbu"``, the certified
    Fourier-transform-based underapproximation, and the others of :mod:`worker.engine.methods`).
    With ``input_sequence`` (N x m) the given plan is certified instead of optimized.
    ``progress`` is called with the fraction of initial states done.  An invalid option, or one the
    method does not read set to other than its default, raises :class:`InvalidProblem`.
    """
    m = get(method)
    options = options or Options()
    x0s = check_x0(x0, problem.n)
    check(problem, m, options)
    if input_sequence is not None:
        input_sequence = check_input_sequence(m, input_sequence, problem.horizon, problem.m)
        if not problem.input_feasible(input_sequence):
            raise InvalidProblem("input_sequence", "a row lies outside the input set")
    t0 = time.perf_counter()
    out = m.solve(problem, x0s, options, input_sequence, progress)
    timing = Timing(precompute_s=out.precompute_s)
    timing.total_s = time.perf_counter() - t0
    timing.solve_s = timing.total_s - timing.precompute_s
    return SolveResult(method=m.name, results=out.results, timing=timing, cache_hit=out.cache_hit,
                       cache_key=problem.key(), grid=out.grid)
