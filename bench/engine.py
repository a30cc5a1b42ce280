"""Engine benchmarks (issue 2): reference cases against what a Python user would write.

    python bench/engine.py [--quick] [--skip-baseline]

Baseline (run in the same process): the stacked box probability by
``scipy.stats.multivariate_normal.cdf`` (fixed seed) maximized by
``scipy.optimize.minimize`` (SLSQP, bounds, finite differences) on -log p.
Every certified bound printed here is checked against plain Monte Carlo of the
returned inputs.  Writes ``bench/figures/figure1.png`` (time per query against n).
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.stats import multivariate_normal

from worker import Box, Gaussian, Options, Problem, System, solve
from worker.engine.estimators.montecarlo import monte_carlo
from worker.engine.model.reference import X1, X2, chain, chain_problem
from worker.engine.support.precompute import precompute
from worker.execution.threads import limit_blas_threads

OUT = Path(__file__).resolve().parent / "figures"


def timed(fn, repeats: int):
    """(last value, median seconds) of ``repeats`` calls; the same seed each time, as a service runs."""
    times, value = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return value, float(np.median(times))


def scipy_baseline(problem: Problem, x0: np.ndarray) -> tuple[float, np.ndarray]:
    """Stacked box Gaussian via multivariate_normal.cdf + SLSQP on -log p (the naive way)."""
    pre = precompute(problem)
    N, n, m = problem.horizon, problem.n, problem.m
    lo = np.concatenate([s.lower for s in problem.tube])
    hi = np.concatenate([s.upper for s in problem.tube])
    # stacked covariance of X = (x_1..x_N): dense, as a user would build it
    G = np.zeros((N * n, N * n))
    for k in range(N):
        Phi = np.eye(n)
        for j in range(k, -1, -1):
            G[k * n:(k + 1) * n, j * n:(j + 1) * n] = Phi
            Phi = Phi @ problem.As[j]
    W = np.kron(np.eye(N), problem.Fs[0] @ problem.system.disturbance.cov @ problem.Fs[0].T)
    cov = G @ W @ G.T + 1e-12 * np.eye(N * n)
    Ax = pre.mean_x0.reshape(N * n, n) @ x0 + pre.mean_c.reshape(-1)
    Hb = pre.mean_U.reshape(N * n, N * m)

    def negl(u):
        mean = Ax + Hb @ u
        p = multivariate_normal(mean, cov, seed=1).cdf(hi, lower_limit=lo)
        return -np.log(max(p, 1e-300))

    res = minimize(negl, np.zeros(N * m), method="SLSQP", bounds=[(-1, 1)] * (N * m))
    return float(np.exp(-res.fun)), res.x.reshape(N, m)


def ours(problem: Problem, x0: np.ndarray, seed: int, **opts):
    return solve(problem, x0, "ftbu", Options(seed=seed, **opts)).results[0]


def check(problem: Problem, x0: np.ndarray, r, samples: int = 200_000) -> str:
    mc = monte_carlo(problem, x0, np.asarray(r.input_sequence), samples, seed=12345)
    ok = r.lower_bound <= mc.probability + 4 * mc.std_error
    return f"MC {mc.probability:.4f}+-{mc.std_error:.4f} {'ok' if ok else 'VIOLATED'}"


def row(name: str, r, t: float, extra: str = "") -> None:
    print(f"{name:<28} bound {r.lower_bound:.4f} est {r.estimate:.4f} se {r.std_error:.1e} "
          f"[{r.bound_source}, {r.samples} pts] median {t * 1e3:8.1f} ms  {extra}", flush=True)


def double_integrator(args) -> None:
    print("== Double integrator (Ts = 0.1, N = 10), W* ~ 0.434 ==")
    problem = chain_problem(2, 1.0, 0.5)
    solve(problem, X1, "chance")                      # warm the cache, as a service would be
    for tol in (1e-3, 4e-3):
        for name, x0 in (("x1", X1), ("x2", X2)):
            r, t = timed(partial(ours, problem, x0, 0, tolerance=tol), args.repeats)
            row(f"FTBU {name} tol={tol:g}", r, t, check(problem, x0, r))
            if not args.skip_baseline and tol == 1e-3:
                (p, U), tb = timed(partial(scipy_baseline, problem, x0), 1)
                print(f"{'  scipy baseline ' + name:<28} value {p:.4f} (uncertified) {tb:8.2f} s   "
                      f"speed-up x{tb / t:,.0f}", flush=True)


def velocity_noise(args) -> None:
    print("== Double integrator with noise on the velocity only (F = [0; 1], var 0.01): singular rows ==")
    A, B = chain(2)
    system = System(A, B, Gaussian(np.zeros(1), 0.01 * np.eye(1)), F=np.array([[0.0], [1.0]]))
    problem = Problem.reach_avoid(system, 10, Box(-np.ones(1), np.ones(1)), Box(-np.ones(2), np.ones(2)),
                                  Box(-0.5 * np.ones(2), 0.5 * np.ones(2)))
    for name, x0 in (("x1", X1), ("x = (-0.6, 0.2)", np.array([-0.6, 0.2]))):
        r, t = timed(partial(ours, problem, x0, 0), args.repeats)
        row(f"FTBU {name} ({r.status})", r, t, check(problem, x0, r))


def table1(args) -> None:
    print("== n = 40, S = [-10,10]^40, T = [-8,8]^40 (paper Table 1) ==")
    problem = chain_problem(40, 10.0, 8.0)
    solve(problem, np.zeros(40), "chance")
    cases = (("x0 = 0", np.zeros(40), 302), ("x0 = 2.5*ones", 2.5 * np.ones(40), 1196),
             ("x0 = [-8.5, 8, ...]", np.tile([-8.5, 8.0], 20), 441))
    for name, x0, paper_s in cases:
        r, t = timed(partial(ours, problem, x0, 0), args.repeats)
        row(name, r, t, f"paper pattern search {paper_s} s (x{paper_s / t:,.0f})  " + check(problem, x0, r))
    if not args.skip_baseline:
        x0 = 2.5 * np.ones(40)
        pre = precompute(problem)
        print("  scipy baseline: one multivariate_normal.cdf call at 400 dimensions, maxpts=4000 "
              "(an SLSQP run needs hundreds):", end=" ", flush=True)
        mean = pre.mean_x0.reshape(-1, 40) @ x0
        t0 = time.perf_counter()
        G = np.zeros((400, 400))
        for k in range(10):
            Phi = np.eye(40)
            for j in range(k, -1, -1):
                G[k * 40:(k + 1) * 40, j * 40:(j + 1) * 40] = Phi
                Phi = Phi @ problem.As[j]
        cov = 0.01 * G @ G.T
        multivariate_normal(mean, cov, seed=1, maxpts=4000).cdf(np.full(400, 10.0), lower_limit=np.full(400, -10.0))
        print(f"{time.perf_counter() - t0:.2f} s", flush=True)


def moderate(args) -> None:
    print("== Moderate probabilities, S = [-1.5,1.5]^n, x0 = 0 (default tolerance 1e-3) ==")
    for n, t in ((10, 0.6), (20, 0.8), (40, 0.8)):
        problem = chain_problem(n, 1.5, t)
        x0 = np.zeros(n)
        solve(problem, x0, "chance")
        r, tm = timed(partial(ours, problem, x0, 0), max(1, args.repeats // 3))
        c = solve(problem, x0, "chance").results[0]
        best = max(monte_carlo(problem, x0, np.asarray(q.input_sequence), 200_000, seed=99).probability
                   for q in (r, c))
        row(f"n={n} T=[-{t},{t}]^n", r, tm, f"Boole {r.chance_bound:.4f}  best plan by MC {best:.4f} "
            f"(gap {best - r.lower_bound:.4f})  " + check(problem, x0, r))


def figure1(args) -> None:
    print("== Figure 1: time per query against n (S = [-10,10]^n, T = [-5,5]^n, 5 random x0 in T) ==")
    rng = np.random.default_rng(0)
    ns, times = [], []
    for n in (2, 4, 10, 20, 40):
        problem = chain_problem(n, 10.0, 5.0)
        solve(problem, np.zeros(n), "chance")
        ts = []
        for i in range(5):
            x0 = rng.uniform(-5, 5, n)
            _, t = timed(partial(ours, problem, x0, i), 1)
            ts.append(t)
        ns.append(n)
        times.append(float(np.median(ts)))
        print(f"n = {n:>2}: median {times[-1] * 1e3:8.1f} ms per query", flush=True)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no plot; pip install -e '.[bench]')")
        return
    OUT.mkdir(exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.semilogy(ns, times, "o-", label="this project (FTBU, certified)")
    ax.set_xlabel("state dimension n")
    ax.set_ylabel("time per query (s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(OUT / "figure1.png", dpi=120)
    print(f"wrote {OUT / 'figure1.png'}")


def main() -> None:
    limit_blas_threads()      # as in the service's worker processes
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--only", choices=["di", "velocity", "table1", "moderate", "figure1"])
    args = ap.parse_args()
    for name, fn in (("di", double_integrator), ("velocity", velocity_noise), ("table1", table1),
                     ("moderate", moderate), ("figure1", figure1)):
        if args.only in (None, name):
            fn(args)


if __name__ == "__main__":
    main()
