"""Double integrator with each disturbance type at the same covariance 0.01 I.

The reference double integrator (Ts = 0.1, u in [-1, 1], N = 10, S = [-1, 1]^2,
T = [-0.5, 0.5]^2, x0 = [0.1, 0.9]) with w drawn from: Gaussian N(0, 0.01 I)
(the exact Genz path, for reference), Student t (dof 5, scale 0.006 I), Laplace
(b = sqrt(0.005)), uniform (half-width sqrt(0.03)), a two-component Gaussian
mixture (means +-[0.05, 0.05]) and 5000 Gaussian draws as ``samples``.  Per type:
the sampled FTBU's certified bound (default options: 99% confidence, tolerance
1e-3), its estimate and certification count, the Monte Carlo truth of the returned
plan (10^6 trajectories drawn here with numpy from the type's definition; for
``samples`` the generating Gaussian), the grid-DP value V*(x0) at spacing 0.01,
and times (cold caches).

Usage: python bench/noise.py [--truth-samples 1000000] [--dp-spacing 0.01]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy

from worker import Gaussian, GaussianMixture, Laplace, Options, Problem, Samples, StudentT, System, Uniform, solve
from worker.engine.model.reference import X1, double_integrator

X0 = X1
MIX_COV = 0.0075 * np.eye(2) - 0.0025 * np.array([[0.0, 1.0], [1.0, 0.0]])


def disturbances() -> dict[str, object]:
    a = np.sqrt(0.03)
    return {
        "gaussian": Gaussian(np.zeros(2), 0.01 * np.eye(2)),
        "student_t": StudentT(np.zeros(2), 0.006 * np.eye(2), 5),
        "laplace": Laplace(np.zeros(2), np.full(2, np.sqrt(0.005))),
        "uniform": Uniform(-a * np.ones(2), a * np.ones(2)),
        "gaussian_mixture": GaussianMixture([0.5, 0.5], [[0.05, 0.05], [-0.05, -0.05]], [MIX_COV, MIX_COV]),
        "samples": Samples(np.random.default_rng(2024).normal(0.0, 0.1, (5000, 2))),
    }


def problem(d) -> Problem:
    """The reference double integrator with disturbance ``d``."""
    di = double_integrator()
    return Problem.reach_avoid(System(di.As[0], di.Bs[0], d), di.horizon, di.input_set, di.initial_set, di.tube[-1])


def draw(d, rng: np.random.Generator, size: int) -> np.ndarray:
    """Draws from the definition of each type, written here (not the package's ``sample``)."""
    if isinstance(d, StudentT):
        z = rng.standard_normal((size, 2)) @ np.linalg.cholesky(d.scale).T
        return z / np.sqrt(rng.chisquare(d.dof, size) / d.dof)[:, None]
    if isinstance(d, Laplace):
        return rng.laplace(d.mean, d.scale, (size, 2))
    if isinstance(d, Uniform):
        return rng.uniform(d.lower, d.upper, (size, 2))
    if isinstance(d, GaussianMixture):
        first = rng.random(size) < d.weights[0]
        return np.where(first[:, None], rng.multivariate_normal(d.means[0], d.covs[0], size),
                        rng.multivariate_normal(d.means[1], d.covs[1], size))
    return rng.normal(0.0, 0.1, (size, 2))       # gaussian, and the generator of the samples


def truth(p: Problem, U: np.ndarray, samples: int, seed: int = 7) -> tuple[float, float]:
    rng = np.random.default_rng(seed)
    hits = 0
    for start in range(0, samples, 1 << 18):
        size = min(1 << 18, samples - start)
        x = np.tile(X0, (size, 1))
        ok = np.ones(size, dtype=bool)
        for k in range(p.horizon):
            x = x @ p.As[k].T + U[k] @ p.Bs[k].T + draw(p.system.disturbance, rng, size)
            ok &= np.all((x >= p.tube[k].lower) & (x <= p.tube[k].upper), axis=1)
        hits += int(ok.sum())
    q = hits / samples
    return q, float(np.sqrt(q * (1 - q) / samples))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truth-samples", type=int, default=1_000_000)
    ap.add_argument("--dp-spacing", type=float, default=0.01)
    args = ap.parse_args()
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.machine()}; FTBU default Options (confidence 0.99, tolerance 1e-3); "
          f"truth {args.truth_samples} trajectories; DP grid spacing {args.dp_spacing}, input spacing 0.1")
    print()
    head = (f"{'type':>17} {'bound':>7} {'estimate':>8} {'cert n':>8} {'source':>24} {'ftbu s':>7} | "
            f"{'truth':>7} {'+-se':>7} | {'DP V*':>6} {'dp s':>6}")
    print(head)
    print("-" * len(head))
    for name, d in disturbances().items():
        p = problem(d)
        t0 = time.perf_counter()
        r = solve(p, X0, "ftbu", Options(seed=0)).results[0]
        t_ftbu = time.perf_counter() - t0
        q, se = truth(p, np.asarray(r.input_sequence), args.truth_samples)
        t0 = time.perf_counter()
        v = solve(p, X0, "dp", Options(grid_spacing=args.dp_spacing, input_spacing=0.1)).results[0].value
        t_dp = time.perf_counter() - t0
        print(f"{name:>17} {r.lower_bound:7.4f} {r.estimate:8.4f} {r.samples:8d} {r.bound_source:>24} "
              f"{t_ftbu:7.2f} | {q:7.4f} {se:7.4f} | {v:6.4f} {t_dp:6.2f}")


if __name__ == "__main__":
    main()
