"""Public reference problems used by tests, benchmarks and docs (DESIGN-free descriptions below).

``cwh``: planar Clohessy-Wiltshire-Hill spacecraft rendezvous, the public MATLAB
toolbox's ``cwhSReachPoint`` example: state (x, y, vx, vy) in km and km/s,
input (Fx, Fy) / mass, zero-order hold with Ts = 20 s, N = 5, a line-of-sight
cone as safe set and a small box around the docking point as target.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from .problem import Gaussian, Problem, System
from .sets import Box, Polytope

__all__ = ["cwh", "CWH_X0"]

CWH_X0 = np.array([-0.75, -0.75, 0.0, 0.0])
"""The toolbox's point example: open loop about 0.87, affine feedback about 1.00."""


def _cwh_matrices(ts: float = 20.0, mass: float = 300.0) -> tuple[np.ndarray, np.ndarray]:
    mu = 6.673e-11 * 5.9472e24 / 1000.0 ** 3          # km^3/s^2
    r0 = 850.0 + 6378.1                                # km
    w = np.sqrt(mu / r0 ** 3)
    Ac = np.zeros((6, 6))
    Ac[0:3, 3:6] = np.eye(3)
    Ac[3, 0], Ac[3, 4] = 3 * w * w, 2 * w
    Ac[4, 3] = -2 * w
    Ac[5, 2] = -w * w
    Bc = np.vstack([np.zeros((3, 3)), np.eye(3) / mass])
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = Ac, Bc
    E = expm(M * ts)
    keep = [0, 1, 3, 4]
    return E[np.ix_(keep, keep)], E[np.ix_(keep, [6, 7])]


def cwh(horizon: int = 5) -> Problem:
    """The CWH rendezvous problem: u in [-0.1, 0.1]^2, w ~ N(0, diag(1e-4, 1e-4, 5e-8, 5e-8))."""
    A, B = _cwh_matrices()
    system = System(A, B, Gaussian(np.zeros(4), np.diag([1e-4, 1e-4, 5e-8, 5e-8])))
    safe = Polytope(np.array([[1.0, 1, 0, 0], [-1, 1, 0, 0], [0, -1, 0, 0],
                              [0, 0, 1, 0], [0, 0, -1, 0], [0, 0, 0, 1], [0, 0, 0, -1]]),
                    np.array([0.0, 0, 2, 0.5, 0.5, 0.5, 0.5]))
    target = Box(np.array([-0.1, -0.1, -0.01, -0.01]), np.array([0.1, 0.0, 0.01, 0.01]))
    return Problem.reach_avoid(system, horizon, Box(-0.1 * np.ones(2), 0.1 * np.ones(2)), safe, target)
