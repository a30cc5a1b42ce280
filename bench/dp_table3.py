"""Paper Table 3: grid DP on the double integrator, against the paper and a transition-matrix DP.

The case of reference values (docs/method.md): Ts = 0.1, u in [-1, 1], w ~ N(0, 0.01 I), N = 10,
S = [-1, 1]^2, T = [-0.5, 0.5]^2, x1 = [0.1, 0.9], x2 = -x1.  For each grid
spacing it times a cold ``worker.engine.solvers.dp.solve_dp`` (blur and interpolate, both x0
in one DP solve) and prints V*(x1), V*(x2) next to the paper's values and
MATLAB times.  The baseline, run in the same process at the coarse spacings
where it fits in memory, is the textbook DP with an explicit G x G transition
matrix per grid input (dense normal-CDF cell masses, grid over S only, as the
paper restricts it); speed-ups are at equal state and input spacings.  A second
table shows how much that baseline's coarse-grid values move with the handling of
grid points on set boundaries (the likely source of the paper's asymmetric values).

Usage: python bench/dp_table3.py [--spacings 0.1 0.05 0.01 0.005 0.0025] [--input-spacing 0.1]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy
from scipy.special import ndtr
from threadpoolctl import threadpool_limits

from worker import Box, Options, Problem
from worker.engine.model.reference import X1, X2, double_integrator
from worker.engine.solvers.dp import clear_cache, solve_dp

PAPER = {0.1: (0.422, 0.527, 11.22), 0.05: (0.506, 0.510, 42.68), 0.01: (0.476, 0.483, 1206.59),
         0.005: (0.478, 0.479, 5710.06)}
NAIVE_MAX_MB = 1024.0


def naive_dp(problem: Problem, h: float, hu: float, boundary: str = "closed") -> tuple[float, float, float, int]:
    """DP with explicit transition matrices: V_k = 1_S max_u P_u V_{k+1}, P_u[i, j] = P(x_i -> cell j).

    Grid points over S only (mass landing outside S is lost, as it should be); V_N is
    the point-sampled indicator of T.  ``boundary`` decides grid points on the boundary
    of S and T: "closed" counts them in (1e-9 tolerance), "open" out, and "float" builds
    the axes with ``np.arange`` and compares exactly, so rounding decides (e.g.
    -1 + 15 * 0.1 > 0.5).  Returns (V(x1), V(x2), seconds, G).
    """
    t0 = time.perf_counter()
    S, T = problem.initial_set, problem.tube[-1]
    if boundary == "float":
        axes = [np.arange(lo, hi + h / 2, h) for lo, hi in zip(S.lower, S.upper, strict=True)]
    else:
        axes = [np.linspace(lo, hi, int(round((hi - lo) / h)) + 1) for lo, hi in zip(S.lower, S.upper, strict=True)]
    tol = {"closed": 1e-9, "open": -1e-9, "float": 0.0}[boundary]
    X = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 2)
    G = X.shape[0]
    std = np.sqrt(np.diag(problem.system.disturbance.cov))
    inputs = np.linspace(-1.0, 1.0, int(np.ceil(2.0 / hu - 1e-9)) + 1)
    A, B = problem.As[0], problem.Bs[0][:, 0]

    def rows(means: np.ndarray) -> np.ndarray:
        """Dense (len(means), G) matrix of cell masses P(mean + w in cell j)."""
        per_axis = [ndtr((ax[None, :] + h / 2 - means[:, [i]]) / std[i])
                    - ndtr((ax[None, :] - h / 2 - means[:, [i]]) / std[i]) for i, ax in enumerate(axes)]
        return (per_axis[0][:, :, None] * per_axis[1][:, None, :]).reshape(len(means), G)

    def member(s: Box) -> np.ndarray:
        return np.all((X >= s.lower - tol) & (X <= s.upper + tol), axis=1)

    P = np.empty((len(inputs), G, G), dtype=np.float32)
    for j, u in enumerate(inputs):
        P[j] = rows(X @ A.T + u * B)
    P = P.reshape(-1, G)
    inside = member(S)
    V = member(T).astype(np.float32)
    for _ in range(problem.horizon - 1):
        V = inside * (P @ V).reshape(len(inputs), G).max(axis=0)
    values = [float((rows(x0 @ A.T + inputs[:, None] * B) @ V).max()) for x0 in (X1, X2)]
    return values[0], values[1], time.perf_counter() - t0, G


def fast_dp(problem: Problem, h: float, hu: float, repeats: int) -> tuple[list[float], float, dict]:
    """Best-of-``repeats`` cold solve (cache cleared each time)."""
    best = np.inf
    for _ in range(repeats):
        clear_cache()
        t0 = time.perf_counter()
        results, info, _, _ = solve_dp(problem, np.array([X1, X2]), Options(grid_spacing=h, input_spacing=hu), None)
        best = min(best, time.perf_counter() - t0)
    return [r.value for r in results], best, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spacings", type=float, nargs="+", default=[0.1, 0.05, 0.01, 0.005, 0.0025])
    parser.add_argument("--input-spacing", type=float, default=0.1)
    args = parser.parse_args()
    problem = double_integrator()
    hu = args.input_spacing
    print(f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
          f"{platform.processor() or platform.machine()}, BLAS threads limited to 1")
    print(f"input spacing {hu}; times: this DP best of 3 (1 below spacing 0.01), cold cache; "
          "paper: MATLAB on a 3.4 GHz i7 (speed-up across machines)\n")
    head = (f"{'spacing':>8} {'cells':>9} {'V(x1)':>7} {'V(x2)':>7} {'time s':>8} | {'paper x1':>8} {'x2':>6} "
            f"{'time s':>8} {'speed-up':>9} | {'naive x1':>8} {'x2':>6} {'G':>5} {'time s':>7} {'speed-up':>8}")
    print(head)
    print("-" * len(head))
    for h in args.spacings:
        (v1, v2), secs, info = fast_dp(problem, h, hu, 3 if h >= 0.01 else 1)
        line = f"{h:>8g} {info['cells']:>9d} {v1:>7.4f} {v2:>7.4f} {secs:>8.3f} | "
        if h in PAPER:
            p1, p2, pt = PAPER[h]
            line += f"{p1:>8.3f} {p2:>6.3f} {pt:>8.2f} {pt / secs:>8.0f}x | "
        else:
            line += f"{'-':>8} {'-':>6} {'-':>8} {'-':>9} | "
        g = int(round(2 / h)) + 1
        naive_mb = (2 / hu + 1) * g**4 * 4 / 2**20
        if naive_mb <= NAIVE_MAX_MB:
            n1, n2, nt, G = naive_dp(problem, h, hu)
            line += f"{n1:>8.4f} {n2:>6.4f} {G:>5d} {nt:>7.3f} {nt / secs:>7.0f}x"
        else:
            line += f"{'-':>8} {'-':>6} {g * g:>5d} {'-':>7} {'-':>8}  (transition matrices: {naive_mb / 1024:.0f} GB)"
        print(line)
    print("\nnaive DP, boundary grid points of S and T counted in (closed), out (open), or by float rounding")
    print(f"{'spacing':>8} {'closed x1':>9} {'x2':>6} {'open x1':>8} {'x2':>6} {'float x1':>8} {'x2':>6}")
    for h in (0.1, 0.05):
        cells = "".join(f" {v1:>8.4f} {v2:>6.4f}" for v1, v2, _, _ in
                        (naive_dp(problem, h, hu, b) for b in ("closed", "open", "float")))
        print(f"{h:>8g}{cells}")


if __name__ == "__main__":
    with threadpool_limits(1):
        main()
