"""The compiled scrambled Sobol sets: nets like scipy's, uniform and independent across seeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import qmc

from worker.engine.estimators.sobol import BITS, scrambled_sobol


@pytest.mark.parametrize("m", [0, 1, 4, 7, 10])
def test_every_elementary_interval_of_the_first_two_coordinates_holds_one_point(m: int) -> None:
    """Sobol's first two coordinates form a (0, m, 2)-net; a lower-triangular scramble keeps it a net."""
    out = np.empty((1 << m, 5))
    scrambled_sobol(out, np.random.default_rng(m))
    for a in range(m + 1):                     # boxes of 2^-a by 2^-(m - a)
        cell = np.floor(out[:, 0] * 2**a).astype(np.int64) * 2**(m - a) + np.floor(out[:, 1] * 2**(m - a))
        assert len(np.unique(cell)) == 1 << m
    for k in range(5):                         # and every coordinate alone is stratified
        assert len(np.unique(np.floor(out[:, k] * 2**m))) == 1 << m


def test_points_lie_on_the_grid_and_match_an_unscrambled_net_in_distribution() -> None:
    """Over many seeds each point is uniform (mean 1/2, variance 1/12) and seeds give independent sets;
    the unscrambled set of the same size has the same one-dimensional strata as scipy's."""
    sets = []
    for seed in range(600):
        out = np.empty((8, 3))
        scrambled_sobol(out, np.random.default_rng(seed))
        assert np.all(out * 2**BITS == np.round(out * 2**BITS))
        sets.append(out)
    v = np.stack(sets)                         # (seeds, points, coordinates)
    se = np.sqrt(1 / 12 / v.shape[0])
    assert np.all(np.abs(v.mean(axis=0) - 0.5) < 4.5 * se)
    assert np.all(np.abs(v.var(axis=0) - 1 / 12) < 0.02)
    first = v[:, 0, 0]
    assert abs(np.corrcoef(first[:-1], first[1:])[0, 1]) < 4.5 / np.sqrt(first.size)
    plain = qmc.Sobol(3, scramble=False).random_base2(3)
    assert sorted(np.floor(plain[:, 2] * 8)) == sorted(np.floor(v[0, :, 2] * 8))
