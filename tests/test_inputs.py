"""worker.engine.optimizers.inputs: feasible starting points, exact feasibility, and the optimizer on closed forms."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from worker.engine.model.problem import Problem
from worker.engine.model.reference import double_integrator
from worker.engine.model.sets import Box, Polytope
from worker.engine.optimizers.inputs import interior_point, make_feasible, maximize

DI = double_integrator()
TRIANGLE = Polytope([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]], [0.0, 0.0, 1.0])   # u >= 0, u_1 + u_2 <= 1


def _with_inputs(input_set: Box | Polytope, m: int) -> Problem:
    """The double integrator's sets with m inputs entering like the first one (B repeated)."""
    B = np.repeat(DI.Bs[0], m, axis=1)
    system = dataclasses.replace(DI.system, B=B)
    assert DI.initial_set is not None
    return Problem.reach_avoid(system, DI.horizon, input_set, DI.initial_set, DI.tube[-1])


def test_interior_point_is_the_centre_of_a_box_and_of_the_triangle_incircle() -> None:
    box = _with_inputs(Box([-1.0, 2.0], [3.0, 4.0]), 2)
    assert np.allclose(interior_point(box), [1.0, 3.0])
    tri = _with_inputs(TRIANGLE, 2)
    r = 1.0 / (2.0 + np.sqrt(2.0))          # incircle of the right triangle with legs 1: r = (a + b - c) / 2
    assert np.allclose(interior_point(tri), [r, r], atol=1e-7)


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(U=arrays(float, (10, 2), elements=st.floats(-3, 3)))
def test_make_feasible_lands_exactly_inside(U: np.ndarray) -> None:
    tri = _with_inputs(TRIANGLE, 2)
    V = make_feasible(tri, U)
    assert tri.input_feasible(V)                                      # exactly, no tolerance
    assert np.all(V @ TRIANGLE.H.T <= TRIANGLE.g)
    if tri.input_feasible(U):
        assert np.array_equal(V, U)                                   # a feasible plan is left alone
    box = _with_inputs(Box([-1.0, -0.5], [1.0, 0.5]), 2)
    assert np.array_equal(make_feasible(box, U), np.clip(U, [-1.0, -0.5], [1.0, 0.5]))


def test_maximize_finds_the_clipped_target_of_a_concave_quadratic() -> None:
    target = np.linspace(-2.0, 2.0, DI.horizon)[:, None]           # half of it outside [-1, 1]

    def fun(U: np.ndarray) -> tuple[float, np.ndarray]:
        d = U - target
        return -float(np.sum(d * d)), -2.0 * d.ravel()

    out = maximize(DI, fun, np.zeros((DI.horizon, 1)), 200, time.perf_counter() + 30)
    assert np.allclose(out.U, np.clip(target, -1.0, 1.0), atol=1e-6)
    assert out.value == fun(out.U)[0] and DI.input_feasible(out.U) and not out.timed_out


def test_maximize_over_a_polytope_and_its_deadline() -> None:
    tri = _with_inputs(TRIANGLE, 2)
    N = tri.horizon

    def fun(U: np.ndarray) -> tuple[float, np.ndarray]:         # max u_1 + 2 u_2 on the triangle: (0, 1)
        return float(U[:, 0].sum() + 2 * U[:, 1].sum()), np.tile([1.0, 2.0], N)

    out = maximize(tri, fun, np.zeros((N, 2)), 200, time.perf_counter() + 30)
    assert tri.input_feasible(out.U) and np.allclose(out.U, np.tile([0.0, 1.0], (N, 1)), atol=1e-6)
    late = maximize(tri, fun, np.full((N, 2), 0.1), 200, time.perf_counter() - 1.0)
    assert late.timed_out and tri.input_feasible(late.U)
