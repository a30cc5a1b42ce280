"""Where a point query's time goes, stage by stage: in process, then over HTTP.

    python -m bench.profile [--queries 60] [--seed 1] [--skip-http]

The double integrator from x0 drawn uniformly from [-0.8, 0.8]^2 (what planners ask, not one
favourable x0), default options, one BLAS thread.  In process, the FTBU stages are timed by
wrapping the solver's own functions (no instrumentation in the product): ``optimize`` (Boole's
maximization, the LP start, the FTBU ascent and the choice between starts), ``pilots`` (the
certification pilots), ``certify`` (the prioritized factorization and the final set), the rest
(precomputation lookup, Boole's bound at the result, the batch loop).  Over HTTP (a real
``python -m service --workers 1`` on loopback, keep-alive, concurrency 1): ``validate`` (decoding
and validating the body as the route does, timed in this process), ``queue`` (the service's
``timing.queue_s``), ``compute`` (the worker's ``precompute_s + solve_s``), ``IPC`` (the rest of
``timing.total_s``: dispatch to the worker and back) and ``HTTP`` (the client's wall time minus
``total_s``: parsing, rendering, the loopback).  Prints medians in milliseconds.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.machine import conditions
from worker.execution.threads import limit_blas_threads

__all__ = ["in_process", "over_http"]

_STAGES = {"optimize": ("maximize_boole", "max_margin_plan", "_surrogate", "ascend", "maximize"),
           "certify": ("prioritized",)}


def _x0s(queries: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.8, 0.8, (queries, 2))


def in_process(queries: int, seed: int) -> dict[str, float]:
    """Median milliseconds per query of each stage (and ``total``), the solver's functions wrapped."""
    from worker import Options, solve
    from worker.engine.model.reference import double_integrator
    from worker.engine.solvers import ftbu

    spent: dict[str, float] = defaultdict(float)

    def timed(stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:     # a point set's estimate: estimate_points(integrand, points, stream, size, ...)
                spent[stage if stage != "sets" else ("pilots" if args[2] in (
                    ftbu._PILOT_STREAM, ftbu._PILOT2_STREAM) else "certify")] += time.perf_counter() - t0
        return wrapper

    originals = {name: getattr(ftbu, name) for names in _STAGES.values() for name in names}
    originals |= {"estimate_points": ftbu.estimate_points}
    try:
        for stage, names in _STAGES.items():
            for name in names:
                setattr(ftbu, name, timed(stage, originals[name]))
        ftbu.estimate_points = timed("sets", originals["estimate_points"])
        problem = double_integrator()
        solve(problem, np.array([0.1, 0.9]), "ftbu", Options())       # warm: caches, point sets
        rows: dict[str, list[float]] = defaultdict(list)
        for x0 in _x0s(queries, seed):
            spent.clear()
            t0 = time.perf_counter()
            solve(problem, x0, "ftbu", Options())
            total = time.perf_counter() - t0
            for stage in ("optimize", "pilots", "certify"):
                rows[stage].append(spent[stage])
            rows["other"].append(total - sum(spent[s] for s in ("optimize", "pilots", "certify")))
            rows["total"].append(total)
    finally:
        for name, fn in originals.items():
            setattr(ftbu, name, fn)
    return {k: 1000 * statistics.median(v) for k, v in rows.items()}


def over_http(queries: int, seed: int) -> dict[str, float]:
    """Median milliseconds per request of validate, queue, compute, IPC, HTTP and the client's wall time."""
    import httpx
    import orjson

    from service.models import UnderapproxRequest
    from service.offload import decode
    from service.testing.servers import ServerProcess, di_request

    bodies = [orjson.dumps(di_request("ftbu") | {"x0": [float(a), float(b)]}) for a, b in _x0s(queries, seed)]
    rows: dict[str, list[float]] = defaultdict(list)
    for body in bodies:
        t0 = time.perf_counter()
        UnderapproxRequest.model_validate(decode(body))
        rows["validate"].append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d, ServerProcess(Path(d), "--workers", "1",
                                                           env={"REACHAVOID_LOG_LEVEL": "warning"}) as s, \
            httpx.Client(base_url=s.url, timeout=60, headers={"content-type": "application/json"}) as client:
        for body in bodies[:5]:             # warm: the worker's caches, the connection
            client.post("/v1/underapprox", content=body).raise_for_status()
        for body in bodies:
            t0 = time.perf_counter()
            r = client.post("/v1/underapprox", content=body)
            wall = time.perf_counter() - t0
            r.raise_for_status()
            timing = r.json()["timing"]
            compute = timing["precompute_s"] + timing["solve_s"]
            rows["queue"].append(timing["queue_s"])
            rows["compute"].append(compute)
            rows["IPC"].append(timing["total_s"] - timing["queue_s"] - compute)
            rows["HTTP"].append(wall - timing["total_s"])
            rows["wall"].append(wall)
    return {k: 1000 * statistics.median(v) for k, v in rows.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-http", action="store_true")
    args = ap.parse_args()
    limit_blas_threads()
    m = in_process(args.queries, args.seed)
    print(f"double integrator, {args.queries} x0 uniform in [-0.8, 0.8]^2, in process (medians, ms):" + conditions())
    print("  " + "  ".join(f"{k} {m[k]:.2f}" for k in ("optimize", "pilots", "certify", "other", "total")))
    if not args.skip_http:
        h = over_http(args.queries, args.seed)
        print("over HTTP, 1 worker, keep-alive, concurrency 1 (medians, ms):")
        print("  " + "  ".join(f"{k} {h[k]:.2f}" for k in ("validate", "queue", "compute", "IPC", "HTTP", "wall")))


if __name__ == "__main__":
    main()
