"""The front door: ``solve(problem, x0, method, options) -> SolveResult``.

The method is looked up in the registry (:mod:`worker.engine.methods`); this module checks what
every method needs (the initial states, the options, the disturbance, given plans) once, and
dispatches.  The service's validation calls the same checks.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .methods import DEFAULT, get, names
from .methods.registry import Method, check_options
from .model.belief import Belief, InitialState, initial_states
from .model.errors import InvalidProblem
from .model.problem import Options, Problem, SolveResult, Timing

__all__ = ["METHODS", "check", "check_initial_states", "check_input_sequence", "solve"]

METHODS = names()
"""The registered method names, the default first."""

if TYPE_CHECKING:
    from .solvers.affine import Given

Progress = Callable[[float], None]


def check_initial_states(method: Method, x0: Any, n: int) -> list[InitialState]:
    """``x0`` as points and beliefs (:func:`~worker.engine.model.belief.initial_states`), a belief only for a
    method that takes them; :class:`InvalidProblem` naming the field otherwise."""
    states = initial_states(x0, n)
    why = method.belief_error()
    belief = next((x for x in states if isinstance(x, Belief)), None)
    if why is not None and belief is not None:
        raise InvalidProblem(belief.loc, why)
    return states


def check_input_sequence(method: Method, U: Any, horizon: int, m: int, loc: str = "input_sequence") -> np.ndarray:
    """A given plan: allowed for ``method``, ``horizon`` rows of ``m`` finite inputs; :class:`InvalidProblem`
    naming ``loc`` otherwise.  (Whether it lies in the input set needs the built set.)"""
    why = method.input_sequence_error()
    if why is not None:
        raise InvalidProblem(loc.split("[")[0], why)
    if len(U) != horizon:
        raise InvalidProblem(loc, f"expected {horizon} rows (the horizon), got {len(U)}")
    for k, row in enumerate(U):
        if np.ndim(row) != 1 or len(row) != m:
            raise InvalidProblem(f"{loc}[{k}]", f"expected {m} inputs (m), got {np.size(row)}")
    plan = np.asarray(U, dtype=float)
    if not np.isfinite(plan).all():
        raise InvalidProblem(loc, "entries must be finite")
    return plan


def check(problem: Problem, method: Method, options: Options, given: Sequence[str] | None = None) -> None:
    """What ``method`` asks of the problem and the options (:class:`InvalidProblem` naming the field):
    valid options, none it does not read, a disturbance it supports."""
    check_options(options, method.options, f"method {method.name!r}", given)
    why = method.disturbance_error(problem.system.disturbance.type)
    if why is not None:
        raise InvalidProblem("method", why)


def _plan(method: Method, problem: Problem, U: Any, loc: str) -> np.ndarray:
    plan = check_input_sequence(method, U, problem.horizon, problem.m, loc)
    if not problem.input_feasible(plan):
        raise InvalidProblem(loc, "a row lies outside the input set")
    return plan


def solve(problem: Problem, x0: Any, method: str = DEFAULT, options: Options | None = None,
          input_sequence: np.ndarray | None = None, progress: Progress | None = None,
          input_sequences: np.ndarray | None = None, policy: Given | None = None) -> SolveResult:
    """Solve ``problem`` for one initial state (shape (n,)) or a batch (shape (B, n)).

    An initial state may also be a Gaussian belief (a :class:`~worker.engine.model.belief.Belief` or
    ``{"mean", "cov"}``, or a list of them; methods that take beliefs): the probability is then over
    x0 and the disturbance together, x0 in the safe set included.
    ``method`` is a registered method's name (:data:`METHODS`; ``"ftbu"``, the certified
    Fourier-transform-based underapproximation, by default; see :mod:`worker.engine.methods`).
    With ``input_sequence`` (N x m) the given plan is certified instead of optimized; with
    ``input_sequences`` (K x N x m, one x0) each candidate plan is, one result per candidate
    (``candidate`` = its index), each at confidence ``1 - (1 - c) / K`` when ``options.simultaneous``
    so that the best of them keeps confidence c; with ``policy`` (a method that certifies given policies:
    a :class:`~worker.engine.solvers.affine.Policy` or ``Tracking``) the given closed-loop policy.
    ``progress`` is called with the fraction of initial states (candidates) done.  An invalid option,
    or one the method does not read set to other than its default, raises :class:`InvalidProblem`.
    """
    m = get(method)
    options = options or Options()
    check(problem, m, options)
    x0s = check_initial_states(m, x0, problem.n)
    given: list[np.ndarray] | np.ndarray | None = None
    if input_sequence is not None:
        given = _plan(m, problem, input_sequence, "input_sequence")
    if input_sequences is not None:
        if input_sequence is not None:
            raise InvalidProblem("input_sequences", "give input_sequence or input_sequences, not both")
        if len(x0s) != 1:
            raise InvalidProblem("x0", "candidate plans (input_sequences) are for one initial state")
        plans = [_plan(m, problem, U, f"input_sequences[{i}]") for i, U in enumerate(input_sequences)]
        if not plans:
            raise InvalidProblem("input_sequences", "expected at least one plan")
        x0s, given = x0s * len(plans), plans
        if options.simultaneous and len(plans) > 1:
            options = dataclasses.replace(options, confidence=1.0 - (1.0 - options.confidence) / len(plans))
    if policy is not None and (why := m.policy_error()) is not None:
        raise InvalidProblem("policy", why)
    t0 = time.perf_counter()
    out = m.solve(problem, x0s, options, given, policy, progress)
    if input_sequences is not None:
        for i, r in enumerate(out.results):
            r.candidate = i
    timing = Timing(precompute_s=out.precompute_s)
    timing.total_s = time.perf_counter() - t0
    timing.solve_s = timing.total_s - timing.precompute_s
    return SolveResult(method=m.name, results=out.results, timing=timing, cache_hit=out.cache_hit,
                       cache_key=problem.key(), grid=out.grid)
