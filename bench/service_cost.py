"""The service's own cost per request: what a small request spends outside the worker's computation.

A ``python -m service`` process on loopback (``--workers 1``) gets ``--requests`` small
chance-method requests on the double integrator, one at a time over one keep-alive connection.
For each, the client's wall time minus the worker's compute (``timing.precompute_s + solve_s``)
is the service's cost: HTTP parsing, decoding and validation, dispatch to the worker and back,
rendering.  It is split into the HTTP side (client time minus ``timing.total_s``, which the
service measures from submission to result) and dispatch (``total_s`` minus the compute).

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


def measure(url: str, requests: int) -> dict[str, float]:
    """Median milliseconds per request: client wall time, the service's cost, its HTTP and dispatch parts."""
    body = json.dumps(di_request("chance")).encode()
    wall, cost, http_side, dispatch = [], [], [], []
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
            http_side.append(dt - timing["total_s"])
            dispatch.append(timing["total_s"] - compute)
    return {name: 1000 * statistics.median(v) for name, v in
            (("wall", wall), ("cost", cost), ("http", http_side), ("dispatch", dispatch))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=400)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d, ServerProcess(Path(d), "--workers", "1",
                                                           env={"REACHAVOID_LOG_LEVEL": "warning"}) as s:
        m = measure(s.url, args.requests)
    print(f"{args.requests} chance requests (double integrator, ~1 KB body), concurrency 1, keep-alive, "
          f"medians: wall {m['wall']:.2f} ms; service cost (wall - compute) {m['cost']:.2f} ms = HTTP side "
          f"{m['http']:.2f} ms + dispatch to the worker and back {m['dispatch']:.2f} ms")


if __name__ == "__main__":
    main()
