"""The batch loop shared by the open-loop methods: one time budget shared adaptively, the optional MC check,
progress."""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Collection, Sequence
from typing import TypeVar

import numpy as np

from ..estimators.montecarlo import monte_carlo
from ..model.belief import Belief, InitialState, mean_of
from ..model.problem import Options, Problem, QueryResult
from . import stop

__all__ = ["Plans", "given_plan", "run_batch", "x0_stream"]

_SLACK = 0.1   # of time_limit_s: past the limit by more than this, initial states are no longer started

S = TypeVar("S", bound=InitialState)
Plans = np.ndarray | Sequence[np.ndarray] | None
"""Given plans: none (optimize), one N x m plan for every initial state, or one per initial state."""


def given_plan(given: Plans, i: int) -> np.ndarray | None:
    """The plan given for the ``i``-th initial state (None: optimize one)."""
    if given is None or (isinstance(given, np.ndarray) and given.ndim == 2):
        return given
    return given[i]


def x0_stream(x0: InitialState) -> int:
    """A seed stream for ``x0`` from its value alone (its mean, and a belief's covariance), so that the
    draws an initial state's answer rests on do not depend on where it stands in a batch or in a part
    of a split one."""
    h = hashlib.blake2b(np.ascontiguousarray(mean_of(x0), dtype=float).tobytes(), digest_size=8)
    if isinstance(x0, Belief):
        h.update(np.ascontiguousarray(x0.cov, dtype=float).tobytes())
    return int.from_bytes(h.digest(), "little")


def run_batch(problem: Problem, x0s: Collection[S], options: Options, start: float,
              solve_one: Callable[[int, S, float], QueryResult],
              progress: Callable[[float], None] | None,
              quick: Callable[[int, S], QueryResult] | None = None) -> list[QueryResult]:
    """Solve every x0 (a point or a :class:`~worker.engine.model.belief.Belief`) by
    ``solve_one(index, x0, deadline)`` within ``options.time_limit_s``, sharing the time adaptively.

    A first pass gives each initial state an equal share of the time left, so the time a quick one
    leaves passes to the ones after it; a second pass spends what the last ones leave on those the
    first pass cut short (status ``time_limit``), weakest bound first, each solved again with an
    equal share of the rest; the second answer replaces the first when it was not cut short.  (Which
    answer is kept never looks at the bounds: keeping the larger of two bounds, each at confidence c,
    would hold only at 1 - 2 (1 - c).)  A
    solve is deterministic given its deadline, so a batch whose limit does not bind gives the
    same answers however it is ordered or split.  An initial state reached just after the time
    limit still gets the quick answer of a zero budget (Boole's bound at the warm start); once
    ``_SLACK`` of the limit more has passed, the ones not yet started get ``quick(index, x0)`` (an
    answer that costs next to nothing, e.g. Boole's bound), or without it status ``time_limit``
    and no bound.  The finished ones are always kept.
    """
    end = start + options.time_limit_s
    items = list(x0s)
    n = len(items)
    results: list[QueryResult] = []
    for i, x0 in enumerate(items):
        now = time.perf_counter()
        if now >= end + _SLACK * options.time_limit_s and quick is not None:
            res = quick(i, x0)
            res.message = (f"the time limit was reached after {i} of {n} initial states; this one got the "
                           "quick answer only")
            res.status = "time_limit"
            res.x0_cov = x0.cov.tolist() if isinstance(x0, Belief) else None
            results.append(res)
            continue
        if now >= end + _SLACK * options.time_limit_s:
            res = QueryResult(x0=mean_of(x0).tolist(), status="time_limit", message=(
                f"the time limit was reached after {i} of {n} initial states; this one was not started"))
            res.x0_cov = x0.cov.tolist() if isinstance(x0, Belief) else None
            results.append(res)
            continue
        results.append(_solved(problem, options, solve_one, i, x0, now + max(end - now, 0.0) / (n - i)))
        if progress is not None:
            progress((i + 1) / n)
    cut = sorted((i for i, r in enumerate(results) if r.status == "time_limit" and r.solve_s is not None),
                 key=lambda i: results[i].lower_bound or 0.0)
    for j, i in enumerate(cut):
        now = time.perf_counter()
        if now >= end or stop.past():       # out of time, or the task was told to stop
            break
        again = _solved(problem, options, solve_one, i, items[i], now + (end - now) / (len(cut) - j))
        if again.status != "time_limit":
            results[i] = again
    return results


def _solved(problem: Problem, options: Options, solve_one: Callable[[int, S, float], QueryResult], i: int,
            x0: S, deadline: float) -> QueryResult:
    """``solve_one`` with the optional Monte Carlo check, the belief's covariance and the time taken."""
    now = time.perf_counter()
    res = solve_one(i, x0, deadline)
    if options.mc_samples > 0 and res.input_sequence is not None:
        mc = monte_carlo(problem, x0, np.asarray(res.input_sequence), options.mc_samples, seed=options.seed + 7,
                         deadline=max(deadline, time.perf_counter()))
        res.mc_estimate, res.mc_std_error = mc.probability, mc.std_error
    res.x0_cov = x0.cov.tolist() if isinstance(x0, Belief) else None
    res.solve_s = time.perf_counter() - now
    return res
