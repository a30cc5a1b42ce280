"""Paper Figure 2: FTBU W* and DP V* over the 0.05 grid of S (1681 initial states).

    python bench/figure2.py [--tolerance 0.01] [--dp-spacing 0.005]

FTBU as batch queries split over ``--processes`` worker processes (as the
service's pool would run them; one BLAS thread each) and one DP solve (many x0
reuse it).  Prints the fraction of points with V* > 0.01 whose
relative gap (V* - W*)/V* is below 30% (the paper: 77.57% with pattern search),
and the number of points where W* > V* + tolerance (must be 0 against a
converged DP).  Writes heatmaps to bench/figures/figure2.png.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from worker import Options, solve
from worker.engine.model.reference import double_integrator
from worker.execution.threads import limit_blas_threads

OUT = Path(__file__).resolve().parent / "figures"


def _ftbu(tolerance: float, x0s: np.ndarray):
    return solve(double_integrator(), x0s, "ftbu", Options(tolerance=tolerance, time_limit_s=3600)).results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--tolerance", type=float, default=1e-3, help="FTBU certified-margin target")
    ap.add_argument("--dp-spacing", type=float, default=0.005)
    ap.add_argument("--processes", type=int, default=2, help="worker processes sharing the FTBU batch")
    ap.add_argument("--gap-tolerance", type=float, default=0.005, help="allowed W* - V* (DP discretization)")
    args = ap.parse_args()
    limit_blas_threads()
    problem = double_integrator()
    axis = np.round(np.arange(-1.0, 1.0 + 1e-9, 0.05), 10)
    xx, yy = np.meshgrid(axis, axis, indexing="ij")
    x0s = np.column_stack([xx.ravel(), yy.ravel()])

    t0 = time.perf_counter()
    dp = solve(problem, x0s, "dp", Options(grid_spacing=args.dp_spacing, input_spacing=0.05))
    t_dp = time.perf_counter() - t0
    t0 = time.perf_counter()
    halves = np.array_split(x0s, args.processes)
    with ProcessPoolExecutor(args.processes, mp_context=get_context("spawn"), initializer=limit_blas_threads) as pool:
        parts = list(pool.map(_ftbu, [args.tolerance] * len(halves), halves))
    t_ftbu = time.perf_counter() - t0
    ftbu_results = [r for part in parts for r in part]
    V = np.array([r.value for r in dp.results])
    W = np.array([r.lower_bound for r in ftbu_results])
    mask = V > 0.01
    rel = np.where(mask, (V - W) / np.where(mask, V, 1.0), np.nan)
    frac = float(np.mean(rel[mask] < 0.3))
    above = int(np.sum(W > V + args.gap_tolerance))
    print(f"grid points {len(x0s)}; DP (spacing {args.dp_spacing}) {t_dp:.2f} s; "
          f"FTBU batch (tolerance {args.tolerance}) {t_ftbu:.2f} s ({t_ftbu / len(x0s) * 1e3:.1f} ms per point)")
    print(f"points with V* > 0.01: {int(mask.sum())}; relative gap < 30%: {100 * frac:.2f}% (paper: 77.57%)")
    print(f"points with W* > V* + {args.gap_tolerance}: {above} (max W* - V* = {np.max(W - V):.4f})")
    statuses = [r.status for r in ftbu_results]
    print(f"statuses: { {s: statuses.count(s) for s in set(statuses)} }")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no plot)")
        return
    OUT.mkdir(exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, data, title in zip(axes, (V, W, rel), ("DP V*", "FTBU certified W*", "(V* - W*)/V* (V* > 0.01)"),
                               strict=True):
        im = ax.imshow(data.reshape(xx.shape).T, origin="lower", extent=(-1, 1, -1, 1), aspect="auto")
        ax.set_title(title)
        ax.set_xlabel("x_1")
        ax.set_ylabel("x_2")
        fig.colorbar(im, ax=ax)
    fig.tight_layout()
    fig.savefig(OUT / "figure2.png", dpi=110)
    print(f"wrote {OUT / 'figure2.png'}")


if __name__ == "__main__":
    main()
