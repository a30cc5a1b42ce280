"""Timing figures that used to be test assertions (a loaded machine made them flaky), measured here.

- the precomputation cache: solve time of repeated ``chance`` queries on one n = 40 system, hits
  against misses (the tests check only that hits happen and skip the precomputation);
- the first time-limited query of a fresh worker: how much of its limit it uses;
- the anytime bound: what FTBU certifies on the n = 40 chain from x0 = 2.5 * ones (W* about 0.9836)
  and from the alternating state (W* about 0.9992) within a 1 s time limit, and how long the answer
  took, on the local pool and on a Dask ``LocalCluster`` (the tests check only that the answers are
  certified bounds with status ``optimal`` or ``time_limit``).

Loopback only, bounded in count.  Usage: python -m bench.time_limits [--repeats 8]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from service.testing.servers import N40, X40, X40_SLOW, LiveServer, timed_request


def _post(url: str, body: dict[str, Any]) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    response = httpx.post(url + "/v1/underapprox", json=body, timeout=120)
    response.raise_for_status()
    return response.json(), time.perf_counter() - t0


def cache(url: str, repeats: int) -> None:
    body = timed_request(5.0, x0=[0.0] * N40) | {"method": "chance", "options": {"time_limit_s": 5.0}}
    body["system"]["disturbance"]["cov"] = [[0.02 if i == j else 0.0 for j in range(N40)] for i in range(N40)]
    answers = [_post(url, body)[0] for _ in range(repeats)]
    work = [(a["cache"]["hit"], a["timing"]["precompute_s"] + a["timing"]["solve_s"]) for a in answers]
    hits = [s for hit, s in work if hit]
    misses = [s for hit, s in work if not hit]
    print(f"cache, n = {N40} chance: {len(misses)} misses, min {1e3 * min(misses):.1f} ms; {len(hits)} hits, "
          f"median {1e3 * statistics.median(hits):.1f} ms; ratio {statistics.median(hits) / min(misses):.2f}")


def first(url: str, label: str) -> None:
    """The first time-limited query a fresh worker runs: it used to stop after a fifth of its limit (the
    pilot's first run also paid one-time costs, so the final set was sized for far less time)."""
    answer, wall = _post(url, timed_request(5.0))
    res = answer["results"][0]
    print(f"{label}: first query of a fresh worker, 5 s limit: answered in {wall:.2f} s ({res['status']}, "
          f"{res['samples']:,} points, bound {res['lower_bound']:.4f})")


def anytime(url: str, label: str) -> None:
    for name, x0 in (("2.5 * ones", X40_SLOW), ("alternating", X40)):
        answer, wall = _post(url, timed_request(1.0, x0=x0))
        res = answer["results"][0]
        print(f"{label}: 1 s limit, x0 = {name}: bound {res['lower_bound']:.4f} ({res['status']}), "
              f"solve {answer['timing']['solve_s']:.2f} s, answered in {wall:.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=8)
    args = parser.parse_args()
    print(f"# time limits: python {platform.python_version()} on {platform.machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        with LiveServer(Path(tmp) / "pool") as server:
            first(server.url, "pool")
            cache(server.url, args.repeats)
            anytime(server.url, "pool")
        from distributed import LocalCluster

        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                LiveServer(Path(tmp) / "dask", scheduler=cluster.scheduler_address) as server:
            anytime(server.url, "dask")


if __name__ == "__main__":
    main()
