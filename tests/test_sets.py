"""worker.engine.model.sets: membership, emptiness, bounding boxes and interval rows against direct computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from worker.engine.model.errors import InvalidProblem
from worker.engine.model.sets import Box, Polytope, intervals_of, stack_intervals

# quarter-integers: exact in binary, so a point on a face is on it for every representation (the
# polytope's membership test allows a relative 1e-12, which no other representation mimics)
quarter = st.integers(-20, 20).map(lambda i: i / 4)
bound = st.one_of(quarter, st.just(-math.inf))     # a lower bound; the upper is lo + width or inf


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(lo=arrays(float, 3, elements=bound), width=arrays(float, 3, elements=st.integers(0, 16).map(lambda i: i / 4)),
       pts=arrays(float, (20, 3), elements=st.integers(-32, 32).map(lambda i: i / 4)))
def test_a_box_its_polytope_and_its_intervals_hold_the_same_points(lo: np.ndarray, width: np.ndarray,
                                                                   pts: np.ndarray) -> None:
    hi = np.where(np.isfinite(lo) & (width < 3.5), lo + width, np.inf)
    box = Box(lo, hi)
    inside = np.array([all(lo[i] <= p[i] <= hi[i] for i in range(3)) for p in pts])   # by hand
    assert np.array_equal(box.contains(pts), inside)
    assert np.array_equal(box.as_polytope().contains(pts), inside)
    assert np.array_equal(intervals_of(box).contains(pts), inside)
    assert not box.is_empty() and not box.as_polytope().is_empty()


@pytest.mark.parametrize("theta", [0.0, 0.3, np.pi / 4, 1.2])
def test_bounding_box_of_a_rotated_square_is_the_closed_form(theta: float) -> None:
    a = 0.7                                            # half-width; centre (1, -2)
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    H = np.vstack([R.T, -R.T])                         # |R^T (x - c)| <= a componentwise
    c = np.array([1.0, -2.0])
    square = Polytope(H, np.full(4, a) + H @ c)
    reach = a * (abs(np.cos(theta)) + abs(np.sin(theta)))
    bb = square.bounding_box()
    assert np.allclose(bb.lower, c - reach, atol=1e-9) and np.allclose(bb.upper, c + reach, atol=1e-9)
    corners = c + (R @ np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]).T).T * a * 0.999
    assert square.contains(corners).all() and not square.contains(c + 1.01 * reach * np.array([1, 0])).any()
    assert not square.is_empty()


def test_emptiness_and_unbounded_sides() -> None:
    assert Polytope([[1.0, 0.0], [-1.0, 0.0]], [0.0, -1.0]).is_empty()      # x <= 0 and x >= 1
    assert Box([0.0, 1.0], [1.0, 0.5]).is_empty()
    slab = Polytope([[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0])                 # |x_1| <= 1, x_2 free
    bb = slab.bounding_box()
    assert np.allclose(bb.lower, [-1.0, -np.inf]) and np.allclose(bb.upper, [1.0, np.inf])


def test_parallel_rows_merge_into_one_interval() -> None:
    p = Polytope([[2.0, 0.0], [-1.0, 0.0], [0.0, 3.0], [4.0, 0.0]], [2.0, 0.5, 3.0, 2.0])
    iv = intervals_of(p)        # x_1 <= 0.5 (the tighter of 1 and 0.5), x_1 >= -0.5, x_2 <= 1
    assert iv.C.shape == (2, 2)
    assert np.allclose(iv.lo, [-0.5, -np.inf]) and np.allclose(iv.hi, [0.5, 1.0])
    pts = np.random.default_rng(0).uniform(-2, 2, (500, 2))
    assert np.array_equal(iv.contains(pts), p.contains(pts))
    both = stack_intervals([iv, intervals_of(Box([-1.0, -1.0], [1.0, 1.0]))])
    assert np.array_equal(both.contains(pts), p.contains(pts) & (np.abs(pts) <= 1).all(axis=1))


def test_invalid_sets_name_their_field() -> None:
    with pytest.raises(InvalidProblem) as info:
        Box([0.0, np.nan], [1.0, 1.0])
    assert info.value.loc == "lower"
    with pytest.raises(InvalidProblem) as info:
        Box([0.0], [1.0, 2.0])
    assert info.value.loc == "upper"
    with pytest.raises(InvalidProblem) as info:
        Polytope([[1.0, np.inf]], [1.0])
    assert info.value.loc == "H"
    assert info.value.within("safe_set").loc == "safe_set.H"
