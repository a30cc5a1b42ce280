"""Load benchmark of the HTTP service (loopback only, bounded in count and time).

Starts its own server (``python -m service`` on a free 127.0.0.1 port, a temporary
data directory), then with httpx + asyncio measures, for the double-integrator query
of the reference problem (S = [-1,1]^2, T = [-0.5,0.5]^2, x0 = [0.1, 0.9]):

- throughput and p50/p95/p99 latency at concurrency 1, 8 and 64 (a repeated system:
  cache hits once each worker has seen it), counting errors and 503s separately;
- cache hit against miss (a fresh system per request: a slightly different covariance);
- the HTTP p50 against a direct in-process ``worker.engine.solve`` p50 (same query, cache hit):
  their difference is the service overhead (validation, queueing, IPC, JSON).

Usage: python bench/load.py [--method ftbu|chance] [--workers 2] [--requests 400] [--max-seconds 60]
       [--concurrency 1 8 64] [--cache-requests 40] [--direct-repeats 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import http.client
import json
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from worker.engine.model.reference import X1, as_request, double_integrator

ROOT = Path(__file__).resolve().parents[1]
DI = as_request(double_integrator(), X1)
"""The reference double integrator from x1 = (0.1, 0.9) as a request body."""


def query(method: str, fresh: int | None = None) -> dict[str, Any]:
    """The query; ``fresh=k`` perturbs the covariance so the system is new to every cache."""
    body = copy.deepcopy(DI)
    body["method"] = method
    if fresh is not None:
        var = 0.01 * (1.0 + 1e-9 * (fresh + 1))
        body["system"]["disturbance"]["cov"] = [[var, 0.0], [0.0, var]]
    return body


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``python -m service`` in a subprocess on a loopback port."""

    def __init__(self, workers: int, data_dir: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "REACHAVOID_LOG_LEVEL": "warning"}
        self.proc = subprocess.Popen([sys.executable, "-m", "service", "--port", str(self.port), "--workers",
                                      str(workers), "--data-dir", data_dir], cwd=ROOT, env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        end = time.monotonic() + 60
        while True:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError("the server did not start")
            time.sleep(0.1)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        finally:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


async def run_load(url: str, bodies: list[dict], concurrency: int, max_seconds: float) -> dict[str, Any]:
    """Send ``bodies`` with ``concurrency`` requests in flight; stop early after ``max_seconds``."""
    latencies: list[float] = []
    server: list[float] = []     # the service's own timing.total_s: queueing + worker + IPC
    hits = {"hit": [], "miss": []}
    counts = {"ok": 0, "503": 0, "error": 0}
    queue: asyncio.Queue = asyncio.Queue()
    for b in bodies:
        queue.put_nowait(b)
    deadline = time.monotonic() + max_seconds

    async def worker() -> None:
        # one client (one keep-alive connection) per simulated planner: httpx's shared pool
        # costs more CPU per request as concurrency grows, which would bill the client to the service
        async with httpx.AsyncClient(base_url=url, timeout=120) as client:
            while not queue.empty() and time.monotonic() < deadline:
                body = queue.get_nowait()
                t0 = time.perf_counter()
                try:
                    r = await client.post("/v1/underapprox", json=body)
                except httpx.HTTPError:
                    counts["error"] += 1
                    continue
                dt = time.perf_counter() - t0
                if r.status_code == 200:
                    answer = r.json()
                    counts["ok"] += 1
                    latencies.append(dt)
                    server.append(answer["timing"]["total_s"])
                    hits["hit" if answer["cache"]["hit"] else "miss"].append(dt)
                elif r.status_code == 503:
                    counts["503"] += 1
                else:
                    counts["error"] += 1

    t0 = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    wall = time.perf_counter() - t0
    return {"concurrency": concurrency, "sent": sum(counts.values()), **counts, "seconds": wall,
            "throughput_rps": counts["ok"] / wall if wall else 0.0,
            "p50_ms": pct(latencies, 50) * 1e3, "p95_ms": pct(latencies, 95) * 1e3, "p99_ms": pct(latencies, 99) * 1e3,
            "server_p50_ms": pct(server, 50) * 1e3, "server_p99_ms": pct(server, 99) * 1e3,
            "hit_p50_ms": pct(hits["hit"], 50) * 1e3, "miss_p50_ms": pct(hits["miss"], 50) * 1e3,
            "hits": len(hits["hit"]), "misses": len(hits["miss"])}


def sequential(url: str, body: dict[str, Any] | None, n: int) -> tuple[float, float]:
    """p50 seconds of ``n`` back-to-back requests over one keep-alive stdlib connection (a client that
    costs next to nothing, so the figure is the service's), and the p50 of the service's ``timing.total_s``."""
    host, port = url.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port))
    data = None if body is None else json.dumps(body).encode()
    times, server = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        if data is None:
            conn.request("GET", "/healthz")
        else:
            conn.request("POST", "/v1/underapprox", body=data, headers={"Content-Type": "application/json"})
        response = conn.getresponse()
        payload = response.read()
        times.append(time.perf_counter() - t0)
        if data is not None:
            server.append(json.loads(payload)["timing"]["total_s"])
    conn.close()
    return statistics.median(times), statistics.median(server) if server else float("nan")


def direct_p50(method: str, repeats: int) -> float:
    """p50 seconds of an in-process ``solve`` of the query (a cache hit after the first call)."""
    from threadpoolctl import threadpool_limits

    from worker import solve
    from worker.tasks.payloads import Query
    from worker.tasks.query import build

    q = build(Query.from_body({**query(method), "options": {}}))
    times = []
    with threadpool_limits(1):
        solve(q.problem, q.x0, q.method, q.options)
        for _ in range(repeats):
            t0 = time.perf_counter()
            solve(q.problem, q.x0, q.method, q.options)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="ftbu", choices=["ftbu", "chance"])
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--requests", type=int, default=400, help="requests per concurrency level (at most)")
    ap.add_argument("--max-seconds", type=float, default=60.0, help="time cap per concurrency level")
    ap.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 64])
    ap.add_argument("--cache-requests", type=int, default=40, help="requests for the hit/miss comparison")
    ap.add_argument("--direct-repeats", type=int, default=20, help="in-process solves for the direct p50")
    ap.add_argument("--json", type=Path, help="where to write the figures (default bench/out/load-METHOD.json)")
    args = ap.parse_args()
    args.json = args.json or ROOT / "bench" / "out" / f"load-{args.method}.json"

    print(f"# load benchmark: method={args.method} workers={args.workers} python {platform.python_version()} "
          f"on {platform.machine()} ({os.cpu_count()} CPUs)")
    direct = direct_p50(args.method, args.direct_repeats)
    with tempfile.TemporaryDirectory() as data:
        server = Server(args.workers, data)
        try:
            # warm every worker's cache for the repeated system
            asyncio.run(run_load(server.url, [query(args.method)] * (4 * args.workers), args.workers, 60))
            rows = [asyncio.run(run_load(server.url, [query(args.method)] * args.requests, c, args.max_seconds))
                    for c in args.concurrency]
            hit = asyncio.run(run_load(server.url, [query(args.method)] * args.cache_requests, 1, args.max_seconds))
            miss = asyncio.run(run_load(server.url, [query(args.method, k) for k in range(args.cache_requests)], 1,
                                        args.max_seconds))
            plain_p50, plain_server_p50 = sequential(server.url, query(args.method), args.direct_repeats)
            health_p50, _ = sequential(server.url, None, 200)
        finally:
            server.stop()

    print(f"{'conc':>5} {'sent':>5} {'ok':>5} {'503':>4} {'err':>4} {'req/s':>8} {'p50 ms':>8} {'p95 ms':>8} "
          f"{'p99 ms':>8} {'srv p50':>8} {'srv p99':>8}")
    for r in rows:
        print(f"{r['concurrency']:>5} {r['sent']:>5} {r['ok']:>5} {r['503']:>4} {r['error']:>4} "
              f"{r['throughput_rps']:>8.1f} {r['p50_ms']:>8.2f} {r['p95_ms']:>8.2f} {r['p99_ms']:>8.2f} "
              f"{r['server_p50_ms']:>8.2f} {r['server_p99_ms']:>8.2f}")
    print("(p50..p99: seen by the client; srv: the service's timing.total_s, queueing + worker + IPC)")
    print(f"cache (concurrency 1): hit p50 {hit['p50_ms']:.2f} ms ({hit['hits']} hits), "
          f"miss p50 {miss['p50_ms']:.2f} ms ({miss['misses']} misses)")
    http_p50 = rows[0]["p50_ms"] if args.concurrency[0] == 1 else hit["p50_ms"]
    print(f"direct in-process solve p50 {direct * 1e3:.2f} ms; HTTP p50 at concurrency 1 {http_p50:.2f} ms (httpx "
          f"async client): ratio {http_p50 / (direct * 1e3):.2f}, overhead {http_p50 - direct * 1e3:.2f} ms")
    print(f"stdlib keep-alive client, back to back: HTTP p50 {plain_p50 * 1e3:.2f} ms (service total_s "
          f"{plain_server_p50 * 1e3:.2f} ms): ratio {plain_p50 / direct:.2f}, service overhead "
          f"{(plain_p50 - direct) * 1e3:.2f} ms; GET /healthz p50 {health_p50 * 1e3:.2f} ms")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"method": args.method, "workers": args.workers, "rows": rows,
                                     "cache_hit": hit, "cache_miss": miss, "direct_p50_ms": direct * 1e3,
                                     "http_p50_ms": http_p50, "plain_http_p50_ms": plain_p50 * 1e3,
                                     "plain_server_total_p50_ms": plain_server_p50 * 1e3,
                                     "healthz_p50_ms": health_p50 * 1e3}, indent=2) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
