"""The batch loop shared by the open-loop methods: one time budget, the optional MC check, progress."""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Sequence
from typing import TypeVar

import numpy as np

from ..estimators.montecarlo import monte_carlo
from ..model.belief import Belief, InitialState, mean_of
from ..model.problem import Options, Problem, QueryResult

__all__ = ["Plans", "given_plan", "run_batch"]

_SLACK = 0.1   # of time_limit_s: past the limit by more than this, initial states are no longer started

S = TypeVar("S", bound=InitialState)
Plans = np.ndarray | Sequence[np.ndarray] | None
"""Given plans: none (optimize), one N x m plan for every initial state, or one per initial state."""


def given_plan(given: Plans, i: int) -> np.ndarray | None:
    """The plan given for the ``i``-th initial state (None: optimize one)."""
    if given is None or (isinstance(given, np.ndarray) and given.ndim == 2):
        return given
    return given[i]


def run_batch(problem: Problem, x0s: Collection[S], options: Options, start: float,
              solve_one: Callable[[int, S, float], QueryResult],
              progress: Callable[[float], None] | None) -> list[QueryResult]:
    """Solve every x0 (a point or a :class:`~worker.engine.model.belief.Belief`) in turn by
    ``solve_one(index, x0, deadline)``, each with an equal share of what is left of ``options.time_limit_s``.

    An anytime answer: an initial state reached just after the time limit still gets the quick
    answer of a zero budget (Boole's bound at the warm start); once ``_SLACK`` of the limit more
    has passed, the ones not yet started get status ``time_limit`` and no bound.  The finished
    ones are always kept.
    """
    end = start + options.time_limit_s
    results = []
    for i, x0 in enumerate(x0s):
        now = time.perf_counter()
        if now >= end + _SLACK * options.time_limit_s:
            res = QueryResult(x0=mean_of(x0).tolist(), status="time_limit", message=(
                f"the time limit was reached after {i} of {len(x0s)} initial states; this one was not started"))
            res.x0_cov = x0.cov.tolist() if isinstance(x0, Belief) else None
            results.append(res)
            continue
        deadline = now + max(end - now, 0.0) / (len(x0s) - i)
        res = solve_one(i, x0, deadline)
        if options.mc_samples > 0 and res.input_sequence is not None:
            mc = monte_carlo(problem, x0, np.asarray(res.input_sequence), options.mc_samples, seed=options.seed + 7,
                             deadline=max(deadline, time.perf_counter()))
            res.mc_estimate, res.mc_std_error = mc.probability, mc.std_error
        res.x0_cov = x0.cov.tolist() if isinstance(x0, Belief) else None
        res.solve_s = time.perf_counter() - now
        results.append(res)
        if progress is not None:
            progress((i + 1) / len(x0s))
    return results
