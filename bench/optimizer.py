"""FTBU's optimizer where Boole's bound is 0: how far short of the optimum does it stop?

    python bench/optimizer.py [--cases 40] [--seed 11]

4-D chain of integrators (Ts = 0.1, w ~ N(0, 0.01 I), u in [-1, 1], S = [-1, 1]^4,
N = 12) with off-centre target boxes.  First the case of tests/test_optimizer.py
(P = 0.1328 at the better plan), over four seeds; then a seeded family of random
targets and initial states, keeping those where Boole's bound is 0 for every plan
and P >= 0.02.  Each FTBU answer (default options) is compared with a reference
optimum: L-BFGS-B to machine precision on 4096 prioritized points, re-ordered at
its own plan four times, started from FTBU's plan, then estimated on 65536 fresh
points.  Since log r is concave the reference is the optimum up to its estimate's
error (std_error ~1e-6).  Plans are also checked by plain Monte Carlo.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from worker import Box, Gaussian, Options, Problem, System, solve  # noqa: E402
from worker.engine.estimators.dense import estimate_dense, prioritized, weights_grad  # noqa: E402
from worker.engine.estimators.gaussian import point_set  # noqa: E402
from worker.engine.estimators.montecarlo import monte_carlo  # noqa: E402
from worker.engine.model.reference import chain  # noqa: E402
from worker.engine.support.precompute import cached_precompute  # noqa: E402
from worker.execution.threads import limit_blas_threads  # noqa: E402

N = 12
CASE = (np.array([-0.02, -0.55, -0.28, -0.17]), np.array([1.0, 0.23, 0.63, 0.44]))
BETTER = np.array([-0.081, -1, -1, 0.785, 1, 1, 1, 1, 1, -0.309, -1, -1])[:, None]


def problem_for(lo: np.ndarray, hi: np.ndarray) -> Problem:
    A, B = chain(4)
    system = System(A, B, Gaussian(np.zeros(4), 0.01 * np.eye(4)))
    return Problem.reach_avoid(system, N, Box([-1.0], [1.0]), Box(-np.ones(4), np.ones(4)), Box(lo, hi))


def reference(problem: Problem, x0: np.ndarray, U0: np.ndarray) -> float:
    """The optimum's probability (see the module docstring)."""
    pre, _ = cached_precompute(problem)
    U = np.asarray(U0, float).reshape(N, 1)
    for rnd in range(4):
        factor = prioritized(pre, x0, U)
        assert factor is not None
        pts = point_set(factor.rows, 512, 8, 100 + rnd).points

        def neg(x: np.ndarray, factor=factor, pts=pts) -> tuple[float, np.ndarray]:
            w, g = weights_grad(pre, factor, x.reshape(N, 1), pts)
            total = w.sum()
            if total <= 0.0:
                return 1e300, np.zeros(x.size)
            used = (w > 0.0) & np.isfinite(g).all(axis=0)
            return -float(np.log(total / w.size)), -(g[:, used] @ w[used]) / total

        res = minimize(neg, U.ravel(), jac=True, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * N,
                       options={"maxiter": 3000, "ftol": 1e-13, "gtol": 1e-10})
        U = np.clip(res.x.reshape(N, 1), -1.0, 1.0)
    factor = prioritized(pre, x0, U)
    assert factor is not None
    return estimate_dense(factor, point_set(factor.rows, 1 << 13, 8, 999)).value


def timed_solve(problem: Problem, x0: np.ndarray, seed: int):
    t0 = time.process_time()
    r = solve(problem, x0, "ftbu", Options(seed=seed)).results[0]
    return r, time.process_time() - t0


def the_case() -> None:
    problem = problem_for(*CASE)
    x0 = np.zeros(4)
    mc = monte_carlo(problem, x0, BETTER, 1_000_000, seed=5)
    print(f"== the test case: target {CASE[0].tolist()} .. {CASE[1].tolist()}, x0 = 0 ==")
    print(f"better plan: MC {mc.probability:.4f} +- {mc.std_error:.4f}")
    for seed in range(4):
        r, t = timed_solve(problem, x0, seed)
        mc = monte_carlo(problem, x0, np.asarray(r.input_sequence), 1_000_000, seed=5)
        print(f"seed {seed}: Boole {r.chance_bound:.3f} bound {r.lower_bound:.4f} est {r.estimate:.4f} "
              f"MC {mc.probability:.4f} +- {mc.std_error:.4f}  iterations {r.iterations}  cpu {t * 1e3:.0f} ms",
              flush=True)


def family(cases: int, seed: int) -> None:
    print(f"== {cases} random off-centre targets with Boole's bound 0 (seed {seed}) ==")
    rng = np.random.default_rng(seed)
    gaps, times, done = [], [], 0
    while done < cases:
        h, c = rng.uniform(0.1, 0.6, 4), rng.uniform(-0.7, 0.7, 4)
        lo, hi = np.maximum(c - h, -1.0), np.minimum(c + h, 1.0)
        x0 = rng.uniform(-0.9, 0.9, 4) * (rng.random() < 0.7)
        problem = problem_for(lo, hi)
        r, t = timed_solve(problem, x0, 0)
        if r.chance_bound > 0.0 or r.estimate < 0.02:
            continue
        done += 1
        best = reference(problem, x0, np.asarray(r.input_sequence))
        gaps.append(best - r.estimate)
        times.append(t)
        if gaps[-1] > 5e-4:
            print(f"  short by {gaps[-1]:.4f}: optimum {best:.4f}, FTBU est {r.estimate:.4f} "
                  f"(target {np.round(lo, 2).tolist()} .. {np.round(hi, 2).tolist()}, x0 {np.round(x0, 2).tolist()})",
                  flush=True)
    g = np.array(gaps)
    print(f"optimum - FTBU estimate: mean {g.mean():.5f}, max {g.max():.4f}, above 5e-4 in {(g > 5e-4).sum()} "
          f"of {g.size}; CPU per query median {np.median(times) * 1e3:.0f} ms, max {np.max(times) * 1e3:.0f} ms")


def main() -> None:
    limit_blas_threads()
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", type=int, default=40)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    the_case()
    family(args.cases, args.seed)


if __name__ == "__main__":
    main()
