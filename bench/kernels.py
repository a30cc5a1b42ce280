"""The vector weights kernels against the scalar reference kernel, in the same process.

    python -m bench.kernels [--queries 12] [--repeats 9]

The double integrator from x0 drawn uniformly from [-0.8, 0.8]^2: each x0 is solved once (default
options) for its plan, and the prioritized factor at that plan weighs
- a final-sized point set (the size the query's certificate used): the vector ``_weights`` of the
  final and pilot sets (one thread) against :func:`weights_grad_kernel` with no inputs, which
  computes the same weights one sample at a time with scipy's special functions;
- the optimizer's 64-point set with the plan's 10 input derivatives: ``weights_grad_sum`` against
  the same reference with gradients.
Prints medians per sample (microseconds) and the ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from worker.execution.threads import limit_blas_threads

__all__ = ["measure"]


def _median_s(repeats: int, fn: Callable[..., Any], *args: Any) -> float:
    fn(*args)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure(queries: int, repeats: int) -> dict[str, float]:
    """Microseconds per sample of the four kernels, summed over the queries' sets."""
    from worker import Options, solve
    from worker.engine.estimators.dense import _weights, prioritized, shifted, weights_grad_kernel, weights_grad_sum
    from worker.engine.estimators.gaussian import point_set
    from worker.engine.model.reference import double_integrator
    from worker.engine.support.precompute import cached_precompute

    problem = double_integrator()
    pre, _ = cached_precompute(problem)
    spent = {"final vector": 0.0, "final scalar": 0.0, "optimizer vector": 0.0, "optimizer scalar": 0.0}
    samples = {"final": 0, "optimizer": 0}
    for i, x0 in enumerate(np.random.default_rng(3).uniform(-0.8, 0.8, (queries, 2))):
        res = solve(problem, x0, "ftbu", Options()).results[0]
        U = np.asarray(res.input_sequence, dtype=float)
        f = prioritized(pre, x0, U)
        assert f is not None
        final = point_set(f.dims, max(res.samples // 8, 64), 8, i)
        opt = point_set(f.dims, 8, 8, 1000 + i)
        lo, hi, G = shifted(pre, f, U)
        G = np.ascontiguousarray(G)
        none = np.zeros((f.rows, 0))
        spent["final vector"] += _median_s(repeats, _weights, f.L, f.lo, f.hi, f.rank, final.points, final.normals)
        spent["final scalar"] += _median_s(repeats, weights_grad_kernel, f.L, f.lo, f.hi, f.rank, none, final.points)
        spent["optimizer vector"] += _median_s(repeats, weights_grad_sum, f.L, lo, hi, f.rank, G, opt.points,
                                               opt.normals)
        spent["optimizer scalar"] += _median_s(repeats, weights_grad_kernel, f.L, lo, hi, f.rank, G, opt.points)
        samples["final"] += final.size
        samples["optimizer"] += opt.size
    return {k: 1e6 * v / samples[k.split()[0]] for k, v in spent.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    limit_blas_threads()
    us = measure(args.queries, args.repeats)
    print(f"double integrator, {args.queries} x0 uniform in [-0.8, 0.8]^2, medians per sample (us):")
    print(f"  final sets: vector {us['final vector']:.3f}, scalar {us['final scalar']:.3f} "
          f"({us['final scalar'] / us['final vector']:.2f}x)")
    print(f"  optimizer sets (10 inputs): vector {us['optimizer vector']:.3f}, scalar {us['optimizer scalar']:.3f} "
          f"({us['optimizer scalar'] / us['optimizer vector']:.2f}x)")


if __name__ == "__main__":
    main()
