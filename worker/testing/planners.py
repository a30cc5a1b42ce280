"""What a planner flies, for the tests and the benchmarks: a tracking controller around FTBU's plan."""

from __future__ import annotations

import numpy as np

from worker import Gaussian, Problem, solve
from worker.engine.solvers.affine import Tracking

__all__ = ["lqr_tracking"]


def lqr_tracking(problem: Problem, x0: np.ndarray, q: float) -> Tracking:
    """FTBU's plan from ``x0``, its mean trajectory as the reference, and a finite-horizon LQR gain
    (Q = q I, R = I) of the first step's matrices: u_k = u_ref_k + K_k (x_k - x_ref_k), saturated."""
    U = np.asarray(solve(problem, x0).results[0].input_sequence, float)       # the default method: FTBU
    A, B = problem.As[0], problem.Bs[0]
    d = problem.system.disturbance
    mean = problem.Fs[0] @ d.mean if isinstance(d, Gaussian) else np.zeros(problem.n)
    xs = [np.asarray(x0, float)]
    for k in range(problem.horizon - 1):
        xs.append(A @ xs[-1] + B @ U[k] + mean)
    P, gains = q * np.eye(problem.n), []
    for _ in range(problem.horizon):
        K = -np.linalg.solve(np.eye(problem.m) + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = q * np.eye(problem.n) + A.T @ P @ (A + B @ K)
    return Tracking(U, np.array(xs), np.array(gains[::-1]))
