"""Shared problem builders for the tests (reference systems of DESIGN section 6)."""

from __future__ import annotations

from math import factorial

import numpy as np

from worker import Box, Gaussian, Problem, System


def chain(n: int, ts: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Chain of integrators (paper eq. 25): A[i][j] = ts^(j-i)/(j-i)!, B[i] = ts^(n-i+1)/(n-i+1)! (1-based i).

    DESIGN section 6 writes B[i] = ts^(n-i)/(n-i)!, one power short of the paper's
    B = [ts^n/n!, ..., ts^2/2, ts]; the paper's form reproduces its tables."""
    A = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            A[i, j] = ts ** (j - i) / factorial(j - i)
    B = np.array([[ts ** (n - i + 1) / factorial(n - i + 1)] for i in range(1, n + 1)])
    return A, B


def chain_problem(n: int, safe: float, target: float, horizon: int = 10, var: float = 0.01) -> Problem:
    A, B = chain(n)
    system = System(A, B, Gaussian(np.zeros(n), var * np.eye(n)))
    return Problem.reach_avoid(system, horizon, Box([-1.0], [1.0]), Box(-safe * np.ones(n), safe * np.ones(n)),
                               Box(-target * np.ones(n), target * np.ones(n)))


def double_integrator() -> Problem:
    return chain_problem(2, 1.0, 0.5)


X1 = np.array([0.1, 0.9])
X2 = -X1
