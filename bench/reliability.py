"""Reliability figures of the service (loopback only, bounded in count and time).

- malformed requests: every structural mutation of ``tests/test_reliability.py`` plus random bad numbers,
  against a live server: how many were tried, how many were not a 422, how many 5xx;
- recovery after ``kill -9`` of the worker running a job: seconds until the next request succeeds;
- throughput of FTBU double-integrator requests (reference values, docs/method.md) on a Dask
  ``LocalCluster`` with 1 and 2 worker processes (1 thread each), at concurrency 8;
- the hardening reproductions of issue 10, one line per item (:mod:`bench.hardening`), and of issue 20
  (:mod:`bench.hardening2`).

Usage: python -m bench.reliability [--malformed 300] [--requests 40] [--idle 10000]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import platform
import random
import signal
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
from distributed import LocalCluster

from bench import hardening, hardening2
from service.testing.cases import PATHS, STRUCTURAL
from service.testing.servers import DI, LiveServer, di_request, timed_request, with_value


def malformed(url: str, count: int, seed: int = 0) -> dict[str, int]:
    """Send the structural cases and ``count`` random bad numbers; counts of tried, non-422 and 5xx."""
    rng = random.Random(seed)
    bodies = [make(di_request("chance")) for make in STRUCTURAL.values()]
    bad = [math.nan, math.inf, -math.inf, "1.0", True, [1.0], {"a": 1}]
    bodies += [with_value(DI | {"method": "chance"}, rng.choice(PATHS), rng.choice(bad)) for _ in range(count)]
    out = {"tried": 0, "not_422": 0, "5xx": 0}
    with httpx.Client(base_url=url, timeout=30) as http:
        for body in bodies:
            r = http.post("/v1/underapprox", content=json.dumps(body), headers={"content-type": "application/json"})
            out["tried"] += 1
            out["not_422"] += r.status_code != 422
            out["5xx"] += r.status_code >= 500
    return out


def recovery(url: str, server: LiveServer) -> float:
    """Seconds from SIGKILL of a running job's worker until a new request succeeds."""
    with httpx.Client(base_url=url, timeout=60) as http:
        job = http.post("/v1/jobs", json=timed_request(30.0)).json()["id"]
        end = time.monotonic() + 30
        while (pid := server.jobs.task_pid(job)) is None:
            assert time.monotonic() < end
            time.sleep(0.01)
        t0 = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        while http.post("/v1/underapprox", json=di_request("chance")).status_code != 200:
            time.sleep(0.01)
        return time.monotonic() - t0


def throughput(url: str, requests: int, concurrency: int = 8) -> float:
    """Requests per second of distinct FTBU double-integrator queries."""
    async def go() -> float:
        sem = asyncio.Semaphore(concurrency)
        async with httpx.AsyncClient(base_url=url, timeout=120) as http:
            async def one(k: int) -> None:
                async with sem:
                    body = di_request("ftbu", tolerance=5e-3) | {"x0": [0.1 - 0.001 * k, 0.9]}
                    assert (await http.post("/v1/underapprox", json=body)).status_code == 200
            await asyncio.gather(*(one(k) for k in range(concurrency)))       # warm every worker
            t0 = time.monotonic()
            await asyncio.gather(*(one(k) for k in range(requests)))
            return requests / (time.monotonic() - t0)
    return asyncio.run(go())


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--malformed", type=int, default=300, help="random bad-number requests")
    parser.add_argument("--requests", type=int, default=40, help="requests per throughput measurement")
    parser.add_argument("--idle", type=int, default=10_000, help="idle partial connections (hardening item 5)")
    args = parser.parse_args(argv)
    print(f"# reliability: python {platform.python_version()} on {platform.machine()} ({os.cpu_count()} CPUs)")
    with tempfile.TemporaryDirectory() as tmp:
        with LiveServer(Path(tmp) / "pool", workers=2) as server:
            m = malformed(server.url, args.malformed)
            print(f"malformed requests: {m['tried']} tried, {m['not_422']} not 422, {m['5xx']} 5xx")
            times = [recovery(server.url, server) for _ in range(3)]
            print("recovery after kill -9 of a busy worker: " + ", ".join(f"{t:.2f} s" for t in times))
        rates: dict[int, Any] = {}
        for n in (1, 2):
            with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                              dashboard_address=None) as cluster, \
                    LiveServer(Path(tmp) / f"dask{n}", scheduler=cluster.scheduler_address) as server:
                rates[n] = throughput(server.url, args.requests)
            print(f"dask workers {n}: {rates[n]:.1f} requests/s (ftbu, concurrency 8, {args.requests} requests)")
        print(f"speed-up 1 -> 2 workers: {rates[2] / rates[1]:.2f}x")
        print("# hardening (issue 10), one line per item")
        hardening.report(Path(tmp), idle=args.idle)
        print("# hardening, second round (issue 20), one line per item")
        hardening2.report(Path(tmp))


if __name__ == "__main__":
    main()
