"""The DP's disturbance kernel keeps all its mass, whatever the truncation.

A box 20 standard deviations wide around x0: the exact probability of staying in it for three
steps is 1 to double precision (the x_3 tail beyond 11 sd is ~1e-29), for every policy.  The
kernel truncated at ``disturbance_sigmas`` and renormalized gives V = 1 up to FFT round-off;
a kernel that drops its tails loses 2 Phi(-s) per axis and step (6e-5 at 4 sd, 5% at 2 sd).
The correlated covariance takes the general (quadrature) kernel, the diagonal one the
separable per-axis filters.
"""

from __future__ import annotations

import numpy as np
import pytest

from worker import Box, Gaussian, Options, Problem, System, solve
from worker.testing import exact

SIGMA = 0.1


def _wide(correlated: bool) -> Problem:
    cov = SIGMA ** 2 * (np.array([[1.0, 0.5], [0.5, 1.0]]) if correlated else np.eye(2))
    system = System(np.eye(2), np.eye(2), Gaussian(np.zeros(2), cov))
    box = Box(-20 * SIGMA * np.ones(2), 20 * SIGMA * np.ones(2))
    return Problem.reach_avoid(system, 3, Box(-0.1 * np.ones(2), 0.1 * np.ones(2)), box, box)


@pytest.mark.slow
def test_the_exact_value_is_one() -> None:
    """The truth used below, for the decoupled case: a product of exact 1-D values."""
    case = exact.Decoupled(np.ones(2), np.ones(2), (exact.gaussian(0.0, SIGMA),) * 2,
                           np.tile([-20 * SIGMA, 20 * SIGMA], (2, 1)), np.tile([-20 * SIGMA, 20 * SIGMA], (2, 1)), 3,
                           u_max=0.1)
    assert case.truth(np.zeros(2), np.zeros((3, 2))) == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("correlated", [False, True], ids=["separable", "general"])
@pytest.mark.parametrize("sigmas", [4.0, 2.0])
def test_dp_value_keeps_the_kernel_mass(correlated: bool, sigmas: float) -> None:
    res = solve(_wide(correlated), np.zeros(2), "dp",
                Options(grid_spacing=0.05, input_spacing=0.1, disturbance_sigmas=sigmas)).results[0]
    assert res.value == pytest.approx(1.0, abs=1e-9)
