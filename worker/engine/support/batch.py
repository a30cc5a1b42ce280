"""The batch loop shared by the open-loop methods: one time budget, the optional MC check, progress."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from ..estimators.montecarlo import monte_carlo
from ..model.problem import Options, Problem, QueryResult

__all__ = ["run_batch"]

_SLACK = 0.1   # of time_limit_s: past the limit by more than this, initial states are no longer started

SolveOne = Callable[[int, np.ndarray, float], QueryResult]   # (index, x0, deadline) -> result


def run_batch(problem: Problem, x0s: np.ndarray, options: Options, start: float, solve_one: SolveOne,
              progress: Callable[[float], None] | None) -> list[QueryResult]:
    """Solve every x0 in turn, each with an equal share of what is left of ``options.time_limit_s``.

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
            results.append(QueryResult(x0=x0.tolist(), status="time_limit", message=(
                f"the time limit was reached after {i} of {len(x0s)} initial states; this one was not started")))
            continue
        deadline = now + max(end - now, 0.0) / (len(x0s) - i)
        res = solve_one(i, x0, deadline)
        if options.mc_samples > 0 and res.input_sequence is not None:
            mc = monte_carlo(problem, x0, np.asarray(res.input_sequence), options.mc_samples, seed=options.seed + 7,
                             deadline=max(deadline, time.perf_counter()))
            res.mc_estimate, res.mc_std_error = mc.probability, mc.std_error
        res.solve_s = time.perf_counter() - now
        results.append(res)
        if progress is not None:
            progress((i + 1) / len(x0s))
    return results
