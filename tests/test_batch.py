"""The batch loop: time shared adaptively under a binding limit, answers independent of order and split."""

from __future__ import annotations

import time

import numpy as np
import pytest

from worker import Box, Laplace, Options, Problem, System, solve
from worker.engine.model.problem import QueryResult
from worker.engine.model.reference import double_integrator
from worker.engine.support.batch import run_batch

X0S = np.array([[0.1, 0.9], [-0.4, 0.2], [0.6, -0.7], [0.0, 0.0], [-0.8, -0.1], [0.3, 0.5]])


def _sleeping(need: list[float], calls: list[tuple[int, float]]):
    """A solve of initial state i that needs ``need[i]`` seconds of sleep: cut at its deadline with the
    fraction done as its bound (status time_limit), else bound 1 (status optimal)."""
    def solve_one(i: int, x0: np.ndarray, deadline: float) -> QueryResult:
        budget = max(deadline - time.perf_counter(), 0.0)
        calls.append((i, budget))
        time.sleep(min(need[i], budget))
        done = min(budget / need[i], 1.0)
        return QueryResult(x0=x0.tolist(), status="optimal" if done >= 1.0 else "time_limit", lower_bound=done)
    return solve_one


def test_time_a_quick_point_leaves_goes_to_the_slow_ones() -> None:
    """Two slow points (0.2 s) among eight quick ones (5 ms) in 1 s: their equal shares (0.1-0.15 s) cut
    them; the second pass gives both what the quick ones after them left, and all finish in time."""
    need = [0.2, 0.005, 0.005, 0.005, 0.2, 0.005, 0.005, 0.005, 0.005, 0.005]
    calls: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    results = run_batch(double_integrator(), np.zeros((len(need), 2)), Options(time_limit_s=1.0), t0,
                        _sleeping(need, calls), None)
    elapsed = time.perf_counter() - t0
    assert [r.status for r in results] == ["optimal"] * len(need)
    assert elapsed < 1.0 + 0.1
    assert [i for i, _ in calls[len(need):]] == [0, 4]        # refined: the cut ones, weakest first
    assert calls[0][1] < need[0] < min(b for i, b in calls[len(need):])


def test_a_single_point_gets_the_whole_limit() -> None:
    calls: list[tuple[int, float]] = []
    results = run_batch(double_integrator(), np.zeros((1, 2)), Options(time_limit_s=0.3), time.perf_counter(),
                        _sleeping([0.2], calls), None)
    assert results[0].status == "optimal" and len(calls) == 1 and calls[0][1] > 0.25


def test_a_binding_limit_never_ends_below_boole() -> None:
    """Forty points in 0.05 s: most are cut, none ends below Boole's bound for its plan search."""
    x0s = np.random.default_rng(5).uniform(-0.8, 0.8, (40, 2))
    out = solve(double_integrator(), x0s, "ftbu", Options(time_limit_s=0.05)).results
    assert all(r.lower_bound is not None and r.chance_bound is not None and r.lower_bound >= r.chance_bound
               for r in out)


def _bounds(problem: Problem, x0s: np.ndarray, options: Options) -> list[float]:
    return [float(r.lower_bound or 0.0) for r in solve(problem, x0s, "ftbu", options).results]


@pytest.mark.slow
def test_bounds_do_not_depend_on_order_or_split() -> None:
    """Gaussian (RQMC point sets per stream) and Laplace (sampled certificates, a seed per x0): the
    whole batch, its two parts and its reverse give every x0 the same bound (the limit does not bind)."""
    laplace = Problem.reach_avoid(System(double_integrator().system.A, double_integrator().system.B,
                                         Laplace([0.0, 0.0], [0.07, 0.07])), 5, Box([-1.0], [1.0]),
                                  Box([-1.0, -1.0], [1.0, 1.0]), Box([-0.5, -0.5], [0.5, 0.5]))
    for problem, x0s, options in ((double_integrator(), X0S, Options()),
                                  (laplace, X0S[:4], Options(tolerance=3e-2, time_limit_s=300))):
        whole = _bounds(problem, x0s, options)
        parts = _bounds(problem, x0s[:1], options) + _bounds(problem, x0s[1:], options)
        backwards = _bounds(problem, x0s[::-1], options)[::-1]
        assert whole == parts == backwards
        assert max(whole) > 0.3
