"""Stochastic reach sets: the CWH set example, the double integrator against DP, workers, the Figure 2 batch.

    python -m bench.reach_sets [--skip-batch]

1. CWH rendezvous (theta = 0.8, 20 directions, slice vx = vy = 0) on the local
   process pool with 2 workers (the service's path: anchor, ray groups, hull),
   methods ftbu and chance; every vertex's plan checked by 10^5 Monte Carlo runs;
   the same rays on 1 worker for the speed-up.  Picture: bench/figures/reach_cwh.png.
2. Double integrator, theta = 0.2 and 0.4 (16 directions) against the DP
   super-level sets {V* >= theta} (grid spacing 0.01): V* at every vertex and at
   random hull points.  Picture: bench/figures/reach_di.png.
3. The paper's Figure 2 batch (1681 initial states, FTBU) over HTTP (2 workers,
   split across the pool) against one process and against two processes in-process.

The machine is shared and noisy: times are wall clock, measured once each.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.client import Client
from service.fanout import reach_set as fan_out
from service.testing.servers import LiveServer
from worker import Options, solve
from worker.engine import reach
from worker.engine.estimators.montecarlo import monte_carlo
from worker.engine.model.reference import as_request, cwh, double_integrator
from worker.execution import PoolExecutor
from worker.execution.threads import limit_blas_threads

OUT = Path(__file__).resolve().parent / "figures"
SLICE = reach.coordinate_slice(4, {2: 0.0, 3: 0.0})


def _load() -> str:
    """The machine's 1-minute load average (2 cores here): the context every time below was measured in."""
    return f"  [load average {os.getloadavg()[0]:.1f}]"


def cwh_body(method: str, directions: int = 20) -> dict[str, Any]:
    return as_request(cwh(), threshold=0.8, slice={"E": SLICE[0].tolist(), "f": SLICE[1].tolist()},
                      directions=directions, method=method, kind="reach_set",
                      options={**Options().__dict__, "tolerance": 5e-3, "time_limit_s": 120.0})


def on_pool(workers: int, body: dict[str, Any]) -> tuple[dict[str, Any], float]:
    """The reach set through the service's fan-out on a local pool of ``workers`` (pool start not timed)."""
    ex = PoolExecutor(workers=workers, queue_size=64)
    ex.start()
    try:
        fan_out(ex, 10.0, body, "warm").future.result()          # the workers' first query compiles/loads kernels
        t0 = time.perf_counter()
        out = fan_out(ex, 10.0, body, "timed").future.result()["response"]
        return out, time.perf_counter() - t0
    finally:
        ex.shutdown()


def check_vertices(problem: Any, out: dict[str, Any], samples: int = 100_000) -> float:
    """The smallest Monte Carlo estimate minus 3 standard errors over the vertices' plans."""
    worst = 1.0
    for v in out["vertices"]:
        mc = monte_carlo(problem, np.array(v["x0"]), np.array(v["input_sequence"]), samples, seed=11)
        worst = min(worst, mc.probability - 3 * mc.std_error)
    return worst


def cwh_section(plt: Any) -> None:
    print("== CWH rendezvous: theta = 0.8, 20 directions, slice vx = vy = 0 (local pool)" + _load())
    results = {}
    for method in ("ftbu", "chance"):
        out, secs = on_pool(2, cwh_body(method))
        worst = check_vertices(cwh(), out)
        results[method] = out
        print(f"  {method:6s} 2 workers: {secs:.2f} s (anchor {out['timing']['anchor_s']:.2f} s, rays "
              f"{out['timing']['rays_s']:.2f} s), area {out['volume']:.4f}, {len(out['vertices'])} vertices, "
              f"min vertex bound {min(v['lower_bound'] for v in out['vertices']):.4f}, "
              f"min MC - 3 se over vertices {worst:.4f}")
    print(f"  area ftbu / chance = {results['ftbu']['volume'] / results['chance']['volume']:.4f}")
    one, secs1 = on_pool(1, cwh_body("ftbu"))
    two, secs2 = on_pool(2, cwh_body("ftbu"))
    for label, out, secs in (("1 worker ", one, secs1), ("2 workers", two, secs2)):
        t = out["timing"]
        print(f"  ftbu rays on {label}: {t['rays_s']:.2f} s wall (total {secs:.2f} s), worker CPU "
              f"{t['rays_cpu_s']:.2f} s = {t['rays_cpu_s'] / t['rays_s']:.2f} workers busy on average")
    print(f"  speed-up 1 -> 2 workers on the rays: {one['timing']['rays_s'] / two['timing']['rays_s']:.2f}x "
          f"(wall clock; the CPU share above shows how much of the second core the machine gave)")
    if plt is None:
        return
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    ax.fill([-2, 0, 2], [-2, 0, -2], color="0.92", label="safe set S (x, y)")
    ax.add_patch(plt.Rectangle((-0.1, -0.1), 0.2, 0.1, color="tab:green", alpha=0.6, label="target"))
    for method, color, style, lw in (("ftbu", "tab:blue", "-o", 3.0), ("chance", "tab:orange", "--o", 1.2)):
        V = np.array([v["x0"][:2] for v in results[method]["vertices"]])
        c = V - V.mean(axis=0)
        ring = V[np.argsort(np.arctan2(c[:, 1], c[:, 0]))]
        ring = np.vstack([ring, ring[:1]])
        ax.plot(ring[:, 0], ring[:, 1], style, ms=3, lw=lw, color=color,
                label=f"{method} (area {results[method]['volume']:.4f})")
    v = results["ftbu"]["vertices"][5]
    p = cwh()
    rng = np.random.default_rng(2)
    for _ in range(8):
        x = np.array(v["x0"])
        path = [x[:2]]
        for k in range(p.horizon):
            x = p.As[k] @ x + p.Bs[k] @ np.array(v["input_sequence"][k]) + p.system.disturbance.sample(rng, 1)[0]
            path.append(x[:2])
        path_a = np.array(path)
        ax.plot(path_a[:, 0], path_a[:, 1], color="0.4", lw=0.7)
    ax.plot([], [], color="0.4", lw=0.7, label="Monte Carlo runs from a vertex")
    _finish(fig, ax, (-1.6, 1.6), (-2.05, 0.1), ("x (km)", "y (km)"),
            "CWH: initial states with P >= 0.8 (vx = vy = 0)", "lower right", "reach_cwh.png")


def di_section(plt: Any) -> None:
    print("== Double integrator against the DP super-level sets (grid spacing 0.01)" + _load())
    problem = double_integrator()
    dp = solve(problem, np.zeros((1, 2)), "dp", Options(grid_spacing=0.01, input_spacing=0.05,
                                                         return_value_function=True))
    assert dp.grid is not None
    vf = dp.grid.value_function
    ax1, ax2 = (np.array(a) for a in vf["axes"])
    Vg = np.array(vf["values"])
    fig, ax = (plt.subplots(figsize=(5.6, 5.2)) if plt is not None else (None, None))
    rng = np.random.default_rng(4)
    for theta, color in ((0.2, "tab:blue"), (0.4, "tab:red")):
        t0 = time.perf_counter()
        rs = reach.reach_set(problem, theta, directions=16, options=Options(tolerance=5e-3))
        secs = time.perf_counter() - t0
        V = np.array([v.x0 for v in rs.vertices])
        pts = np.vstack([V, rng.dirichlet(np.ones(len(V)), 200) @ V])
        vals = np.array([r.value for r in solve(problem, pts, "dp", Options(grid_spacing=0.01,
                                                                          input_spacing=0.05)).results])
        cell = (ax1[1] - ax1[0]) * (ax2[1] - ax2[0])
        level = float((Vg >= theta).sum() * cell)
        print(f"  theta {theta}: {secs:.2f} s (1 process), {len(V)} vertices, area {rs.volume:.4f} vs DP level "
              f"set {level:.4f} ({100 * rs.volume / level:.1f}%), min V* over vertices and 200 hull points "
              f"{vals.min():.4f}")
        if ax is not None:
            c = V - V.mean(axis=0)
            ring = V[np.argsort(np.arctan2(c[:, 1], c[:, 0]))]
            ring = np.vstack([ring, ring[:1]])
            ax.plot(ring[:, 0], ring[:, 1], "-o", ms=3, color=color, label=f"FTBU set, theta = {theta}")
            ax.contour(ax1, ax2, Vg.T, levels=[theta], colors=[color], linestyles="dashed")
    if ax is None:
        return
    ax.plot([], [], "k--", label="DP {V* >= theta}")
    _finish(fig, ax, (-1, 1), (-1, 1), ("x_1", "x_2"), "Double integrator: reach sets inside the DP level sets",
            "lower left", "reach_di.png")


def _finish(fig: Any, ax: Any, xlim: tuple, ylim: tuple, labels: tuple[str, str], title: str, legend: str,
            name: str) -> None:
    """Limits, labels, legend; write bench/figures/<name>."""
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_title(title)
    ax.legend(loc=legend, fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / name, dpi=110)
    print(f"  wrote {OUT / name}")


def _ftbu(x0s: np.ndarray) -> list:
    return solve(double_integrator(), x0s, "ftbu", Options(time_limit_s=3600)).results


def batch_section() -> None:
    print("== Figure 2 batch: 1681 initial states, FTBU" + _load())
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    axis = np.round(np.arange(-1.0, 1.0 + 1e-9, 0.05), 10)
    X = np.array([[a, b] for a in axis for b in axis])
    t0 = time.perf_counter()
    one = _ftbu(X)
    t_one = time.perf_counter() - t0
    with ProcessPoolExecutor(2, mp_context=get_context("spawn"), initializer=limit_blas_threads) as pool:
        list(pool.map(_ftbu, [X[:2], X[2:4]]))                      # warm both processes
        t0 = time.perf_counter()
        parts = list(pool.map(_ftbu, np.array_split(X, 2)))
        t_two = time.perf_counter() - t0
    with LiveServer(Path(tempfile.mkdtemp()), workers=2) as srv, Client(srv.url, timeout=600) as client:
        body = as_request(double_integrator(), method="ftbu", options={"time_limit_s": 600})
        client.underapprox({**body, "x0": X[:4].tolist()})
        t0 = time.perf_counter()
        http = client.underapprox({**body, "x0": X.tolist()})
        t_http = time.perf_counter() - t0
    W1 = np.array([r.lower_bound for r in one])
    W2 = np.array([r.lower_bound for part in parts for r in part])
    Wh = np.array([r.lower_bound for r in http.results])
    assert np.allclose([r.x0 for r in http.results], X)
    print(f"  in-process, 1 process: {t_one:.2f} s; in-process, 2 processes: {t_two:.2f} s; "
          f"over HTTP (2 workers, split): {t_http:.2f} s")
    print(f"  results in order; max |bound difference| HTTP vs 2 processes {np.abs(Wh - W2).max():.2e}, "
          f"vs 1 process {np.abs(Wh - W1).max():.2e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-batch", action="store_true", help="skip the Figure 2 batch (about a minute)")
    args = ap.parse_args()
    limit_blas_threads()
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        OUT.mkdir(exist_ok=True)
    except ImportError:
        plt = None
        print("(matplotlib not installed: no pictures)")
    cwh_section(plt)
    di_section(plt)
    if not args.skip_batch:
        batch_section()


if __name__ == "__main__":
    main()
