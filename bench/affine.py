"""Affine disturbance feedback (method "affine") against the open-loop FTBU plan and the DP value.

    python bench/affine.py [--only cwh|di|chains|structure|beliefs|figures] [--repeats 3]

Every certified bound is printed with a plain Monte Carlo of the saturated closed loop
(fresh draws).  Times are wall-clock seconds on this (shared, noisy) machine, median of
``--repeats`` warm runs, with the open-loop FTBU time of the same process as the baseline.
Writes bench/figures/affine_di.png (open loop vs affine vs DP on a coarse grid of the
double integrator) and bench/figures/affine_cwh.png (Monte Carlo trajectories on CWH).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from engine import timed  # (bench/engine.py: a script's own folder is on sys.path)

from worker import Box, Options, Problem, solve
from worker.engine.model.belief import Belief, InitialState
from worker.engine.model.reference import CWH_X0, X1, X2, chain_problem, cwh, double_integrator
from worker.engine.solvers.affine import (
    Draws,
    Policy,
    closed_loop_monte_carlo,
    draw_normals,
    innovation_form,
    innovations,
    input_box,
    lqr_gains,
    nominal_trajectory,
    open_loop,
    simulate,
    state_weights,
)
from worker.execution.threads import limit_blas_threads
from worker.testing.planners import lqr_tracking

OUT = Path(__file__).resolve().parent / "figures"
MC = 400_000


def _policy(res) -> Policy:
    return Policy.from_dict(res.policy)


def _compare(name: str, problem: Problem, x0: InitialState, repeats: int, dp: float | None = None,
             **options) -> Policy:
    opts = Options(**options)
    solve(problem, x0, "affine", opts)                       # warm: compiled kernels, caches
    ol, t_ol = timed(lambda: solve(problem, x0, "ftbu", opts).results[0], repeats)
    af, t_af = timed(lambda: solve(problem, x0, "affine", opts).results[0], repeats)
    mc = closed_loop_monte_carlo(problem, x0, _policy(af), MC, seed=12345)
    line = (f"{name}: open loop {ol.lower_bound:.4f} ({t_ol:.2f} s) | affine {af.lower_bound:.4f} "
            f"[{af.bound_source}, {af.status}, {af.samples} samples] ({t_af:.2f} s, {t_af / t_ol:.1f}x) | "
            f"MC of the saturated policy {mc.probability:.4f} +- {mc.std_error:.4f}")
    if dp is not None:
        gap = (af.lower_bound - ol.lower_bound) / (dp - ol.lower_bound)
        line += f" | DP {dp:.4f}: {100 * gap:.0f}% of the open-loop-to-DP gap closed"
    print(line, flush=True)
    return _policy(af)


def cwh_case(args) -> None:
    print("== CWH rendezvous, x0 = (-0.75, -0.75, 0, 0), N = 5 (toolbox: open 0.87; chance-affine 1.00 "
          "in 15.9 s, uniform-risk 2.1 s) ==")
    for seed in range(3):
        _compare(f"seed {seed}", cwh(), CWH_X0, args.repeats, seed=seed)


def di_case(args) -> None:
    print("== Double integrator (DP: converged value about 0.479 for both) ==")
    problem = double_integrator()
    dp = solve(problem, np.array([X1, X2]), "dp", Options(grid_spacing=0.005, input_spacing=0.05)).results
    for name, x0, v in (("x1", X1, dp[0].value), ("x2", X2, dp[1].value)):
        _compare(name, problem, x0, args.repeats, dp=v)


def chains(args) -> None:
    print("== Chains of integrators, S = [-1.5,1.5]^n, x0 = 0 (moderate probabilities), time limit 30 s ==")
    for n, t in ((10, 0.6), (20, 0.8), (40, 0.8)):
        _compare(f"n={n} T=[-{t},{t}]^n", chain_problem(n, 1.5, t), np.zeros(n), 1)


def _structured(problem: Problem, x0: np.ndarray, U: np.ndarray, Z: Draws) -> tuple[float, float]:
    """Best of the LQR-shaped innovation gains on the draws ``Z`` (the search's first stage): (rho, hit rate)."""
    e_mean = np.zeros((problem.horizon, problem.n))
    Qs = state_weights(problem, nominal_trajectory(problem, x0, U, e_mean))
    _, half = input_box(problem)
    best = (0.0, float(simulate(problem, x0, open_loop(U, problem.n), Z)[0].mean()))
    for rho in 10.0 ** np.arange(-3.0, 3.25, 0.25):
        pol = innovation_form(problem, lqr_gains(problem, Qs, rho * np.diag(1 / half ** 2)), U, e_mean)
        best = max(best, (float(rho), float(simulate(problem, x0, pol, Z)[0].mean())), key=lambda t: t[1])
    return best


def structure(args) -> None:
    print("== Structure: LQR-shaped gains (best input weight of a fine grid, offsets = the open-loop plan) "
          "vs the full lower-triangular K and offsets (the method) ==")
    for name, problem, x0 in (("CWH", cwh(), CWH_X0), ("DI x1", double_integrator(), X1),
                              ("chain n=10", chain_problem(10, 1.5, 0.6), np.zeros(10))):
        U = np.asarray(solve(problem, x0, "ftbu").results[0].input_sequence)
        Z = draw_normals(problem, np.random.default_rng(777), 200_000)      # fresh draws for both
        rho, p_lqr = _structured(problem, x0, U, Z)
        full = _policy(solve(problem, x0, "affine").results[0])
        p_full = float(simulate(problem, x0, full, Z)[0].mean())
        print(f"{name}: open loop {simulate(problem, x0, open_loop(U, problem.n), Z)[0].mean():.4f} | "
              f"LQR-shaped (rho={rho:.3g}) {p_lqr:.4f} | full K {p_full:.4f}   (MC on 200,000 fresh draws)",
              flush=True)


def _trajectories(problem: Problem, x0: np.ndarray, policy: Policy, runs: int, seed: int) -> np.ndarray:
    """States (runs, N + 1, n) of the saturated loop u_k = clip(d_k + sum_j K_kj e_j)."""
    E = innovations(problem, draw_normals(problem, np.random.default_rng(seed), runs).Z)
    N, m = problem.horizon, problem.m
    lo, hi = problem.input_set.lower, problem.input_set.upper
    xs = [np.tile(x0, (runs, 1))]
    for k in range(N):
        v = policy.offsets[k] + E.reshape(runs, -1) @ policy.feedback[k * m:(k + 1) * m].T
        xs.append(xs[-1] @ problem.As[k].T + np.clip(v, lo, hi) @ problem.Bs[k].T + E[:, k])
    return np.stack(xs, axis=1)


def figures(args) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(exist_ok=True)
    # the double integrator on a coarse grid of S
    problem = double_integrator()
    g = np.linspace(-1.0, 1.0, args.grid)
    pts = np.array([[a, b] for b in g for a in g])
    opts = Options(tolerance=0.01, time_limit_s=4.0 * len(pts))
    t0 = time.perf_counter()
    ol = np.array([r.lower_bound for r in solve(problem, pts, "ftbu", opts).results]).reshape(len(g), len(g))
    t1 = time.perf_counter()
    af = np.array([r.lower_bound for r in solve(problem, pts, "affine", opts).results]).reshape(len(g), len(g))
    t2 = time.perf_counter()
    dp = np.array([r.value for r in solve(problem, pts, "dp", Options(grid_spacing=0.01)).results]).reshape(
        len(g), len(g))
    print(f"DI grid {len(g)}x{len(g)}: open loop {t1 - t0:.1f} s, affine {t2 - t1:.1f} s; "
          f"max(affine - DP) = {np.max(af - dp):+.4f}, min(affine - open loop) = {np.min(af - ol):+.4f}, "
          f"mean gain {np.mean(af - ol):.4f}; share of the open-loop-to-DP gap closed where it is > 0.01: "
          f"{np.mean(((af - ol) / (dp - ol))[dp - ol > 0.01]):.2f}", flush=True)
    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    for ax, data, title in zip(axes, (ol, af, dp), ("open loop (FTBU) bound", "affine feedback bound",
                                                    "DP value V*"), strict=False):
        im = ax.imshow(data, origin="lower", extent=(-1, 1, -1, 1), vmin=0, vmax=1, cmap="viridis")
        ax.set_title(title)
        ax.set_xlabel("x_1")
        ax.set_ylabel("x_2")
        fig.colorbar(im, ax=ax)
    gap = np.where(dp - ol > 0.01, (af - ol) / np.maximum(dp - ol, 1e-12), np.nan)
    im = axes[3].imshow(gap, origin="lower", extent=(-1, 1, -1, 1), vmin=0, vmax=1, cmap="magma")
    axes[3].set_title("gap closed: (affine - open) / (DP - open)")
    fig.colorbar(im, ax=axes[3])
    fig.tight_layout()
    fig.savefig(OUT / "affine_di.png", dpi=110)
    # CWH trajectories of both policies
    problem = cwh()
    ftbu = solve(problem, CWH_X0, "ftbu").results[0]
    aff = solve(problem, CWH_X0, "affine").results[0]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharey=True)
    for ax, pol, title in ((axes[0], open_loop(np.asarray(ftbu.input_sequence), 4), "open loop (FTBU plan)"),
                           (axes[1], _policy(aff), "affine disturbance feedback")):
        X = _trajectories(problem, CWH_X0, pol, 300, 3)
        ok = simulate(problem, CWH_X0, pol, draw_normals(problem, np.random.default_rng(3), 300))[0]
        for i in range(X.shape[0]):
            ax.plot(X[i, :, 0], X[i, :, 1], color="tab:blue" if ok[i] else "tab:red", alpha=0.25, lw=0.8)
        ax.plot([-1.2, 0, 1.2], [-1.2, 0, -1.2], "k-", lw=1)                  # line-of-sight cone
        ax.add_patch(plt.Rectangle((-0.1, -0.1), 0.2, 0.1, fill=False, ec="green", lw=1.5))
        ax.set_title(f"{title}: {ok.mean():.2f} of 300 kept")
        ax.set_xlim(-1.0, 0.6)
        ax.set_ylim(-1.0, 0.1)
        ax.set_xlabel("x (km)")
    axes[0].set_ylabel("y (km)")
    fig.tight_layout()
    fig.savefig(OUT / "affine_cwh.png", dpi=110)
    print("wrote bench/figures/affine_di.png and bench/figures/affine_cwh.png")


def beliefs(args) -> None:
    print("== From a Gaussian belief about x0 (double integrator): optimized policies (with their feedback on x0, "
          "and without it on the same draws) and an LQR tracking gain around FTBU's plan ==")
    problem = double_integrator()
    free = Problem(problem.system, problem.horizon, Box([-np.inf], [np.inf]), problem.tube, problem.initial_set)
    for label, mean, cov in (("N(X1, diag(0.1, 0.05)^2)", np.asarray(X1, float), np.diag([0.01, 0.0025])),
                             ("N(0, 0.2^2 I)", np.zeros(2), 0.04 * np.eye(2))):
        belief = Belief(mean, cov)
        pol = _compare(label, problem, belief, args.repeats)
        assert pol.x0_feedback is not None
        blind = Policy(pol.offsets + (pol.x0_feedback @ mean).reshape(pol.offsets.shape), pol.feedback)
        mc = closed_loop_monte_carlo(problem, belief, blind, MC, seed=12345)       # the same draws
        print(f"  the same policy reacting to the mean instead of x0: MC {mc.probability:.4f}", flush=True)
    _compare("the point X1", problem, X1, args.repeats)
    tr = lqr_tracking(problem, X1, 10.0)
    for label, prob in (("box inputs", problem), ("no input bound", free)):
        for start_label, start in (("N(X1, diag(0.1, 0.05)^2)", Belief(np.asarray(X1, float),
                                                                        np.diag([0.01, 0.0025]))), ("X1", X1)):
            solve(prob, start, "affine", Options(), policy=tr)
            res, t = timed(lambda p=prob, x=start: solve(p, x, "affine", Options(), policy=tr).results[0],
                           args.repeats)
            mc = closed_loop_monte_carlo(prob, start, tr, 1_000_000, seed=54321)
            print(f"LQR tracking, {label}, from {start_label}: {res.lower_bound:.4f} [{res.bound_source}] ({t:.2f} s)"
                  f" | MC of the loop as flown {mc.probability:.4f} +- {mc.std_error:.4f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", choices=["cwh", "di", "chains", "structure", "beliefs", "figures"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--grid", type=int, default=9, help="points per axis of the DI figure's grid")
    args = ap.parse_args()
    _threads = limit_blas_threads()  # noqa: F841  (keep alive: one BLAS thread, as in a worker)
    for name, fn in (("cwh", cwh_case), ("di", di_case), ("chains", chains), ("structure", structure),
                     ("beliefs", beliefs), ("figures", figures)):
        if args.only in (None, name):
            fn(args)


if __name__ == "__main__":
    main()
