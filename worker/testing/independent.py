"""Independent reference computations: nothing here imports the estimator."""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

from worker import Box, Gaussian, Polytope, Problem


def tube_probability_1d(a: float, b: float, x0: float, us: list[float], mean: float, std: float,
                        sets: list[tuple[float, float]], points: int = 4001) -> float:
    """P(x_k in [lo_k, hi_k], k=1..N) for x_{k+1} = a x_k + b u_k + w, w ~ N(mean, std^2),
    by propagating the sub-density on a fine grid with the trapezoid rule."""
    lo, hi = sets[0]
    grid = np.linspace(lo, hi, points)
    dens = norm.pdf(grid, a * x0 + b * us[0] + mean, std)
    for k in range(1, len(sets)):
        lo, hi = sets[k]
        new = np.linspace(lo, hi, points)
        kern = norm.pdf(new[:, None], a * grid[None, :] + b * us[k] + mean, std)
        dens = np.trapezoid(kern * dens[None, :], grid, axis=1)
        grid = new
    return float(np.trapezoid(dens, grid))


def _matrix(value: object, k: int, default_dim: int) -> np.ndarray:
    """Step k's matrix as the user wrote it: one matrix, a list of N, or None (the identity)."""
    if value is None:
        return np.eye(default_dim)
    a = np.asarray(value, dtype=float)
    return a if a.ndim == 2 else a[k]


def _inside(s: Box | Polytope, x: np.ndarray) -> np.ndarray:
    if isinstance(s, Box):
        return np.all((x >= s.lower) & (x <= s.upper), axis=-1)
    return np.all(x @ s.H.T <= s.g, axis=-1)


def brute_monte_carlo(problem: Problem, x0: np.ndarray, U: np.ndarray, samples: int, seed: int) -> tuple[float, float]:
    """Plain simulation from the system as given (A, B, F, the disturbance's mean and covariance:
    not the per-step matrices the package derives), with an eigen square root drawn here."""
    rng = np.random.default_rng(seed)
    sys_ = problem.system
    d = sys_.disturbance
    assert isinstance(d, Gaussian)
    vals, vecs = np.linalg.eigh(d.cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    x = np.tile(np.asarray(x0, float), (samples, 1))
    n = x.shape[1]
    if problem.initial_set is not None and not bool(_inside(problem.initial_set, x[0])):
        return 0.0, 0.0
    ok = np.ones(samples, dtype=bool)
    for k in range(problem.horizon):
        w = d.mean + rng.standard_normal((samples, d.dim)) @ root.T
        x = x @ _matrix(sys_.A, k, n).T + U[k] @ _matrix(sys_.B, k, n).T + w @ _matrix(sys_.F, k, n).T
        ok &= _inside(problem.tube[k], x)
    p = ok.mean()
    return float(p), float(np.sqrt(max(p * (1 - p), 1e-12) / samples))
