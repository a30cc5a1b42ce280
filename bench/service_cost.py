"""The service's own cost per request: what a small request spends outside the worker's computation.

A ``python -m service`` process on loopback (``--workers 1``) gets ``--requests`` small
chance-method requests on the double integrator, one at a time over one keep-alive connection.
For each, the server's own time (its access log's ``duration_ms``: from the request's head to the
last byte of the answer handed to the socket) minus the worker's compute (``timing.precompute_s +
solve_s``) is the service's cost: decoding and validation, dispatch to the worker and back,
rendering.  The client's wall time minus the compute is printed too (it adds the client and the
loopback), and the part of the server's time outside ``timing.total_s`` (which the service measures
from submission to result): the HTTP side.

Usage: python -m bench.service_cost [--requests 400]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import httpx

from service.testing.servers import ServerProcess, di_request

__all__ = ["measure"]


def measure(url: str, requests: int, log: Path) -> dict[str, float]:
    """Median milliseconds per request: client wall time and its excess over the compute, the server's cost,
    its HTTP and dispatch parts (``log``: the server's JSON access log)."""
    body = json.dumps(di_request("chance")).encode()
    wall, cost, computes, totals = [], [], [], []
    with httpx.Client(base_url=url, timeout=30, headers={"content-type": "application/json"}) as client:
        for i in range(requests + 20):
            t0 = time.perf_counter()
            r = client.post("/v1/underapprox", content=body)
            dt = time.perf_counter() - t0
            r.raise_for_status()
            if i < 20:      # warm-up: the worker's cache, the connection
                continue
            timing = r.json()["timing"]
            compute = timing["precompute_s"] + timing["solve_s"]
            wall.append(dt)
            cost.append(dt - compute)
            computes.append(compute)
            totals.append(timing["total_s"])
    time.sleep(0.5)
    served = [json.loads(line)["duration_ms"] / 1000 for line in log.read_text().splitlines()
              if '"POST /v1/underapprox' in line][20:]
    server = [s - c for s, c in zip(served, computes, strict=True)]
    http_side = [s - t for s, t in zip(served, totals, strict=True)]
    dispatch = [t - c for t, c in zip(totals, computes, strict=True)]
    return {name: 1000 * statistics.median(v) for name, v in
            (("wall", wall), ("client", cost), ("cost", server), ("http", http_side), ("dispatch", dispatch))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=400)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d, ServerProcess(Path(d), "--workers", "1",
                                                           env={"REACHAVOID_LOG_LEVEL": "info"}) as s:
        m = measure(s.url, args.requests, s.log)
    print(f"{args.requests} chance requests (double integrator, ~1 KB body), concurrency 1, keep-alive, "
          f"medians: client wall {m['wall']:.2f} ms ({m['client']:.2f} ms over the compute); the server's "
          f"own cost (its time - compute) {m['cost']:.2f} ms: HTTP side {m['http']:.2f} ms, dispatch to the "
          f"worker and back {m['dispatch']:.2f} ms")


if __name__ == "__main__":
    main()
