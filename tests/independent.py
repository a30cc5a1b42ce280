"""Independent reference computations: nothing here imports the estimator."""

from __future__ import annotations

import numpy as np
from scipy.stats import norm

from worker import Problem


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


def brute_monte_carlo(problem: Problem, x0: np.ndarray, U: np.ndarray, samples: int, seed: int) -> tuple[float, float]:
    """Plain simulation with a Cholesky-free eigen square root drawn here, not by the package."""
    rng = np.random.default_rng(seed)
    d = problem.system.disturbance
    vals, vecs = np.linalg.eigh(d.cov)
    root = vecs * np.sqrt(np.clip(vals, 0.0, None))
    x = np.tile(np.asarray(x0, float), (samples, 1))
    ok = np.ones(samples, dtype=bool)
    for k in range(problem.horizon):
        w = d.mean + rng.standard_normal((samples, d.dim)) @ root.T
        x = x @ problem.As[k].T + U[k] @ problem.Bs[k].T + w @ problem.Fs[k].T
        s = problem.tube[k]
        if hasattr(s, "lower"):
            ok &= np.all((x >= s.lower) & (x <= s.upper), axis=1)
        else:
            ok &= np.all(x @ s.H.T <= s.g, axis=1)
    p = ok.mean()
    return float(p), float(np.sqrt(max(p * (1 - p), 1e-12) / samples))
