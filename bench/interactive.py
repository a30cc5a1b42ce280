"""The interactive figures over HTTP: what a planner waits for, on a fresh ``python -m service --workers 2``.

    python -m bench.interactive [--only di,chain,figure2,affine,reach] [--queries 200]

- ``di``: the double integrator from x0 drawn uniformly from [-0.8, 0.8]^2 (FTBU, default options),
  keep-alive; concurrency 1 (p50, p99) and concurrency 8 (requests per second, p99, errors);
- ``chain``: the 40-state chain from x0 = 2.5 * 1: each worker's first query of the system (two at
  once on a fresh server, one per worker), then later queries one at a time; the bounds;
- ``figure2``: the paper's Figure 2 batch (1681 x0 on the 0.05 grid of S, default options) in one
  request: seconds, statuses, and each bound against the same points solved in this process with a
  limit that never binds (the best this open-loop method finds);
- ``affine``: CWH from its reference x0, the double integrator from (0.1, 0.9), the chain n = 10;
- ``reach``: the double integrator at theta 0.4 with 16 directions, CWH at theta 0.8 in the slice
  vx = vy = 0 with 20 directions (default options).

Wall-clock seconds measured by the client (the load generator shares the machine's cores), with the
machine's load average and CPU calibration (:mod:`bench.machine`) printed beside each section.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.machine import conditions
from service.testing.servers import ServerProcess
from worker import Options, solve
from worker.engine.model.reference import CWH_X0, X1, as_request, chain_problem, cwh, double_integrator
from worker.engine.reach import coordinate_slice
from worker.execution.threads import limit_blas_threads

__all__ = ["main"]


def _ms(values: list[float], q: float) -> float:
    return 1000 * float(np.quantile(values, q))


def _post(http: httpx.Client, path: str, body: dict[str, Any]) -> tuple[float, dict[str, Any]]:
    t0 = time.perf_counter()
    r = http.post(path, json=body)
    dt = time.perf_counter() - t0
    r.raise_for_status()
    return dt, r.json()


def di(url: str, queries: int) -> None:
    print("== double integrator, x0 uniform in [-0.8, 0.8]^2, FTBU" + conditions())
    base = as_request(double_integrator(), method="ftbu")
    bodies = [base | {"x0": x.tolist()} for x in np.random.default_rng(7).uniform(-0.8, 0.8, (queries, 2))]
    with httpx.Client(base_url=url, timeout=60) as http:
        for b in bodies[:10]:
            _post(http, "/v1/underapprox", b)
        walls = [_post(http, "/v1/underapprox", b)[0] for b in bodies]
    print(f"  concurrency 1: p50 {_ms(walls, 0.5):.2f} ms, p99 {_ms(walls, 0.99):.2f} ms ({queries} queries)")

    async def flood() -> tuple[list[float], int, float]:
        latencies: list[float] = []
        errors = 0
        todo = iter(bodies * 2)
        async with httpx.AsyncClient(base_url=url, timeout=60) as client:
            async def one() -> None:
                nonlocal errors
                for b in todo:
                    t0 = time.perf_counter()
                    r = await client.post("/v1/underapprox", json=b)
                    latencies.append(time.perf_counter() - t0)
                    errors += r.status_code != 200
            t0 = time.perf_counter()
            await asyncio.gather(*(one() for _ in range(8)))
            return latencies, errors, time.perf_counter() - t0
    latencies, errors, seconds = asyncio.run(flood())
    print(f"  concurrency 8: {len(latencies) / seconds:.0f} requests/s, p50 {_ms(latencies, 0.5):.2f} ms, "
          f"p99 {_ms(latencies, 0.99):.2f} ms, {errors} errors ({len(latencies)} requests)")


def chain(url: str) -> None:
    print("== chain n = 40 from x0 = 2.5 * 1, FTBU" + conditions())
    body = as_request(chain_problem(40, 10.0, 8.0), [2.5] * 40, method="ftbu")

    async def first_two() -> list[tuple[float, float, int]]:
        async with httpx.AsyncClient(base_url=url, timeout=60) as client:
            async def one() -> tuple[float, float, int]:
                t0 = time.perf_counter()
                r = (await client.post("/v1/underapprox", json=body)).json()
                return time.perf_counter() - t0, r["results"][0]["lower_bound"], r["cache"]["hit"]
            return list(await asyncio.gather(one(), one()))
    firsts = asyncio.run(first_two())
    with httpx.Client(base_url=url, timeout=60) as http:
        later = [_post(http, "/v1/underapprox", body) for _ in range(20)]
    print("  first queries (one per worker): " + ", ".join(f"{t:.3f} s (bound {b:.4f}, cache hit {h})"
                                                         for t, b, h in firsts))
    print(f"  later: p50 {statistics.median(t for t, _ in later):.3f} s, max {max(t for t, _ in later):.3f} s, "
          f"bounds {min(r['results'][0]['lower_bound'] for _, r in later):.4f}-"
          f"{max(r['results'][0]['lower_bound'] for _, r in later):.4f}")


def figure2(url: str) -> None:
    print("== Figure 2 batch: 1681 x0, FTBU, default options" + conditions())
    axis = np.round(np.arange(-1.0, 1.0 + 1e-9, 0.05), 10)
    X = np.array([[a, b] for a in axis for b in axis])
    body = as_request(double_integrator(), method="ftbu") | {"x0": X.tolist()}
    with httpx.Client(base_url=url, timeout=600) as http:
        _post(http, "/v1/underapprox", body | {"x0": X[:4].tolist()})
        seconds, answer = _post(http, "/v1/underapprox", body)
    W = np.array([r["lower_bound"] for r in answer["results"]])
    statuses = Counter(r["status"] for r in answer["results"])
    print(f"  over HTTP: {seconds:.2f} s, statuses {dict(statuses)}")
    t0 = time.perf_counter()
    best = np.array([r.lower_bound for r in solve(double_integrator(), X, "ftbu", Options(time_limit_s=3600)).results])
    print(f"  the same points in this process with a limit that never binds: {time.perf_counter() - t0:.1f} s; "
          f"points more than 0.01 below it: {int(np.sum(W < best - 0.01))}, above it by 0.01: "
          f"{int(np.sum(W > best + 0.01))}")


def affine(url: str) -> None:
    print("== affine feedback" + conditions())
    cases = {"CWH": as_request(cwh(), CWH_X0.tolist(), method="affine"),
             "double integrator": as_request(double_integrator(), list(X1), method="affine"),
             "chain n = 10": as_request(chain_problem(10, 10.0, 8.0), [2.5] * 10, method="affine")}
    with httpx.Client(base_url=url, timeout=120) as http:
        for name, body in cases.items():
            _post(http, "/v1/underapprox", body)                      # the system's first query
            runs = [_post(http, "/v1/underapprox", body) for _ in range(3)]
            r = runs[-1][1]["results"][0]
            print(f"  {name}: {statistics.median(t for t, _ in runs):.3f} s (median of 3 warm), "
                  f"bound {r['lower_bound']:.4f}, status {r['status']}")


def reach(url: str) -> None:
    print("== reach sets" + conditions())
    E, f = coordinate_slice(4, {2: 0.0, 3: 0.0})
    cases = {"double integrator, theta 0.4, 16 directions":
             as_request(double_integrator(), threshold=0.4, directions=16),
             "CWH, theta 0.8, slice vx = vy = 0, 20 directions":
             as_request(cwh(), threshold=0.8, directions=20, slice={"E": E.tolist(), "f": f.tolist()})}
    with httpx.Client(base_url=url, timeout=120) as http:
        for name, body in cases.items():
            _post(http, "/v1/reach_sets", body)
            runs = [_post(http, "/v1/reach_sets", body) for _ in range(3)]
            r = runs[-1][1]
            print(f"  {name}: {statistics.median(t for t, _ in runs):.3f} s (median of 3 warm), "
                  f"status {r['status']}, {len(r['vertices'])} vertices, volume {r['volume']:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", default="di,chain,figure2,affine,reach")
    ap.add_argument("--queries", type=int, default=200)
    args = ap.parse_args()
    limit_blas_threads()
    wanted = args.only.split(",")
    with tempfile.TemporaryDirectory() as d, ServerProcess(Path(d), "--workers", "2") as s:
        if "chain" in wanted:            # first: the workers have not seen the system yet
            chain(s.url)
        if "di" in wanted:
            di(s.url, args.queries)
        if "affine" in wanted:
            affine(s.url)
        if "reach" in wanted:
            reach(s.url)
        if "figure2" in wanted:
            figure2(s.url)


if __name__ == "__main__":
    main()
