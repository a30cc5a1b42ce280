"""Many planners at once: lanes, fair share per key, cooperative deadlines and cancellation (issue 18).

Starts ``python -m service --workers 2`` (loopback, a temporary data directory, two API keys) and measures:

1. mixed: while client ``bulk`` keeps 4 long requests in flight (a reach set with 64 directions, an
   affine query, a DP at grid 0.0025, another reach set), 60 sequential double-integrator queries of
   client ``planner``: p50, p99, errors, and how many long requests finished meanwhile;
2. fair: ``planner``'s sequential queries alone, then while ``flood`` keeps 24 concurrent short
   queries in flight: the two p50s and their ratio;
3. deadlines: DP (grid 0.005, input 0.002, time_limit_s 2), affine (mc_samples 1e7, time_limit_s 2),
   reach sets of 1024 directions (time_limit_s 2, 20 and the default 30), FTBU n = 100, N = 100
   (time_limit_s 10), and two more that stop inside long computations: FTBU n = 40 certifying a given
   plan at tolerance 1e-5 (a final set of seconds, time_limit_s 10) and DP on a 4-D grid of 3.7 million
   cells (time_limit_s 2): seconds to the answer, its status, and whether the worker processes are the same;
4. cancel: DELETE of a running job (a reach set of 1024 directions, FTBU's final certificate of that
   given plan, the 4-D DP inside a step): seconds until it is cancelled, workers unchanged,
   and the seconds of a double-integrator query sent right after;
5. dask (``--dask``): a real ``LocalCluster`` (2 workers, 1 thread each) behind the service: a 256-point
   batch against the local pool's bounds, a reach set, an affine query and a job cancel.

Pass figures (issue 18): p50 <= 60 ms and p99 <= 250 ms with no errors while the long client finishes
work; the flooded p50 within 2.5x of solo; every deadline within its limit + 1.5 s with the same
workers; each cancel within 1.5 s with the same workers, the query right after it < 0.3 s.

Usage: python -m bench.lanes [--only mixed fair deadlines cancel dask] [--dask]
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import platform
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.testing.servers import ServerProcess, timed_request
from worker.engine.model.reference import X1, as_request, chain_problem, double_integrator

KEYS = {"planner": "tok-planner", "bulk": "tok-bulk", "flood": "tok-flood"}
DI = as_request(double_integrator(), X1)
DI_PROBLEM = as_request(double_integrator())


def auth(name: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[name]}"}


def query(method: str = "ftbu", **options: Any) -> dict[str, Any]:
    body = copy.deepcopy(DI) | {"method": method}
    if options:
        body["options"] = options
    return body


def reach(directions: int, **options: Any) -> dict[str, Any]:
    body = copy.deepcopy(DI_PROBLEM) | {"threshold": 0.3, "directions": directions}
    if options:
        body["options"] = options
    return body


LONG = [("/v1/reach_sets", reach(64)), ("/v1/underapprox", query("affine")),
        ("/v1/underapprox", query("dp", grid_spacing=0.0025)), ("/v1/reach_sets", reach(64))]


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def descendants(pid: int) -> set[int]:
    """The pids of every process under ``pid`` (the worker pools, their fork server and managers)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {p for p, pp in parents.items() if pp in frontier} - out
        out |= frontier
    return out


def warm(url: str, who: str) -> None:
    """A few concurrent double-integrator queries: every interactive worker has the system cached."""
    def one() -> None:
        httpx.post(url + "/v1/underapprox", json=query(), headers=auth(who), timeout=60)
    threads = [threading.Thread(target=one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def sequential(url: str, who: str, n: int) -> tuple[list[float], int]:
    """``n`` double-integrator queries one after another: their seconds and the errors."""
    times, errors = [], 0
    with httpx.Client(base_url=url, headers=auth(who), timeout=60) as http:
        http.post("/v1/underapprox", json=query())          # this client's connection
        for _ in range(n):
            t0 = time.perf_counter()
            r = http.post("/v1/underapprox", json=query())
            times.append(time.perf_counter() - t0)
            errors += r.status_code != 200
    return times, errors


async def keep_in_flight(url: str, who: str, bodies: list[tuple[str, dict[str, Any]]], until: asyncio.Event,
                         counts: dict[str, int]) -> None:
    """One loop per body: send it again as soon as its answer comes, until ``until`` is set."""
    async with httpx.AsyncClient(base_url=url, headers=auth(who), timeout=300) as http:
        async def loop(path: str, body: dict[str, Any]) -> None:
            while not until.is_set():
                r = await http.post(path, json=body)
                key = "done" if r.status_code == 200 else f"status {r.status_code}"
                counts[key] = counts.get(key, 0) + 1
        await asyncio.gather(*(loop(p, b) for p, b in bodies))


def with_background(url: str, who: str, bodies: list[tuple[str, dict[str, Any]]], settle_s: float,
                    measure: Any) -> tuple[Any, dict[str, int]]:
    """``measure()`` while ``who`` keeps ``bodies`` in flight (started ``settle_s`` before)."""
    counts: dict[str, int] = {"done": 0}
    loop = asyncio.new_event_loop()
    until = asyncio.Event()
    thread = threading.Thread(target=loop.run_until_complete,
                              args=(keep_in_flight(url, who, bodies, until, counts),), daemon=True)
    thread.start()
    time.sleep(settle_s)
    try:
        result = measure()
    finally:
        loop.call_soon_threadsafe(until.set)
    thread.join(timeout=600)
    return result, counts


def mixed(url: str, n: int) -> None:
    (times, errors), counts = with_background(url, "bulk", LONG, 3.0, lambda: sequential(url, "planner", n))
    p50, p99 = pct(times, 50) * 1000, pct(times, 99) * 1000
    ok = p50 <= 60 and p99 <= 250 and errors == 0 and counts["done"] > 0
    print(f"mixed: {n} sequential DI queries beside 4 long ones: p50 {p50:.1f} ms, p99 {p99:.1f} ms, max "
          f"{max(times) * 1000:.1f} ms, errors {errors}; long requests answered meanwhile: {counts} "
          f"-> {'PASS' if ok else 'FAIL'} (p50 <= 60, p99 <= 250, no errors, long work done)")


def fair(url: str, n: int) -> None:
    solo, _ = sequential(url, "planner", n)
    flood = [("/v1/underapprox", query())] * 24
    (busy, errors), counts = with_background(url, "flood", flood, 1.0, lambda: sequential(url, "planner", n))
    ratio = statistics.median(busy) / statistics.median(solo)
    print(f"fair: planner p50 solo {statistics.median(solo) * 1000:.1f} ms, while another key floods 24 "
          f"concurrent queries {statistics.median(busy) * 1000:.1f} ms (p99 {pct(busy, 99) * 1000:.1f} ms, errors "
          f"{errors}); ratio {ratio:.2f}; flood answered {counts} -> {'PASS' if ratio <= 2.5 else 'FAIL'} (<= 2.5)")


DEADLINES = [
    ("DP grid 0.005, input 0.002", "/v1/underapprox",
     query("dp", grid_spacing=0.005, input_spacing=0.002, time_limit_s=2.0), 2.0),
    ("affine mc_samples 1e7", "/v1/underapprox", query("affine", mc_samples=10_000_000, time_limit_s=2.0), 2.0),
    ("reach set 1024 directions", "/v1/reach_sets", reach(1024, time_limit_s=2.0), 2.0),
    ("reach set 1024 directions", "/v1/reach_sets", reach(1024, time_limit_s=20.0), 20.0),
    ("reach set 1024 directions", "/v1/reach_sets", reach(1024), 30.0),
    ("FTBU n = 100, N = 100", "/v1/underapprox",
     as_request(chain_problem(100, 2.0, 1.0, horizon=100), np.zeros(100), method="ftbu",
                options={"time_limit_s": 10.0}), 10.0),
]


def certify_plan(seconds: float) -> dict[str, Any]:
    """FTBU on the n = 40 chain certifying a given plan at tolerance 1e-5: pilots, then one final set of seconds."""
    return timed_request(seconds) | {"input_sequence": [[0.0]] * 10}


def dp_4d(seconds: float) -> dict[str, Any]:
    """DP on the 4-D chain, grid 0.07 (44^4 = 3.7 million cells, near the server's max_dp_cells), 3 inputs."""
    return as_request(chain_problem(4, 1.0, 0.5), np.zeros(4), method="dp",
                      options={"grid_spacing": 0.07, "input_spacing": 1.0, "time_limit_s": seconds})


DEADLINES += [("FTBU n = 40, a given plan at tolerance 1e-5", "/v1/underapprox", certify_plan(10.0), 10.0),
              ("DP 4-D, grid 0.07", "/v1/underapprox", dp_4d(2.0), 2.0)]


def _status(r: httpx.Response) -> str:
    body = r.json()
    if r.status_code != 200:
        return f"{r.status_code} {body.get('code')}"
    if "results" in body:
        return f"200 {','.join(sorted({x['status'] for x in body['results']}))}"
    return f"200 {body['status']}"


def deadlines(url: str, server_pid: int) -> None:
    with httpx.Client(base_url=url, headers=auth("planner"), timeout=120) as http:
        for label, path, body, limit in DEADLINES:
            before = descendants(server_pid)
            t0 = time.perf_counter()
            r = http.post(path, json=body)
            dt = time.perf_counter() - t0
            same = descendants(server_pid) == before
            ok = dt <= limit + 1.5 and same
            print(f"deadline: {label}, time_limit_s {limit:g}: {dt:.2f} s, {_status(r)}, workers "
                  f"{'unchanged' if same else 'CHANGED'} -> {'PASS' if ok else 'FAIL'} (<= {limit + 1.5:g} s)")


CANCELS = [("a reach set of 1024 directions", reach(1024) | {"kind": "reach_set"}, 1.0),
           ("FTBU's final certificate (n = 40, tolerance 1e-5)", certify_plan(60.0), 6.0),
           ("DP 4-D, grid 0.07, inside a step", dp_4d(60.0), 2.0)]


def running(http: httpx.Client) -> float:
    """Tasks running on workers in every lane (/metrics): a cancelled task counts until its worker is free."""
    return sum(float(line.split()[-1]) for line in http.get("/metrics").text.splitlines()
               if line.startswith("reachavoid_lane_tasks{") and 'state="running"' in line)


def cancel_job(http: httpx.Client, body: dict[str, Any], after_s: float) -> tuple[float, float, float, int]:
    """Submit a job, DELETE it ``after_s`` seconds after it started running, and send a double-integrator
    query as soon as it is cancelled: (seconds to cancelled, seconds until its workers are free, seconds of
    that query, its status code)."""
    job = http.post("/v1/jobs", json=body).json()["id"]
    while http.get(f"/v1/jobs/{job}").json()["status"] != "running":
        time.sleep(0.05)
    time.sleep(after_s)
    t0 = time.perf_counter()
    http.delete(f"/v1/jobs/{job}")
    while http.get(f"/v1/jobs/{job}").json()["status"] not in ("cancelled", "failed", "succeeded"):
        time.sleep(0.02)
    ended = time.perf_counter() - t0
    t1 = time.perf_counter()
    r = http.post("/v1/underapprox", json=query())
    after = time.perf_counter() - t1
    while running(http) > 0:
        time.sleep(0.02)
    return ended, time.perf_counter() - t0, after, r.status_code


def cancel(url: str, server_pid: int) -> None:
    warm(url, "planner")
    with httpx.Client(base_url=url, headers=auth("planner"), timeout=60) as http:
        for label, body, after_s in CANCELS:
            before = descendants(server_pid)
            ended, freed, after, code = cancel_job(http, body, after_s)
            time.sleep(2.0)      # a worker that was killed would be replaced by now
            same = descendants(server_pid) == before
            ok = freed <= 1.5 and same and after < 0.3 and code == 200
            print(f"cancel: DELETE of {label}: cancelled after {ended:.2f} s, its workers free after {freed:.2f} s "
                  f"and {'unchanged' if same else 'CHANGED'}, the query right after {after * 1000:.0f} ms -> "
                  f"{'PASS' if ok else 'FAIL'} (free <= 1.5 s, < 300 ms)")


def dask(data: Path, keys: Path, local_url: str) -> None:
    from distributed import LocalCluster

    batch = query("ftbu") | {"x0": [[x, y] for x in np.linspace(-0.9, 0.9, 16) for y in np.linspace(-0.9, 0.9, 16)]}
    with httpx.Client(base_url=local_url, headers=auth("planner"), timeout=300) as http:
        local = http.post("/v1/underapprox", json=batch).json()["results"]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            ServerProcess(data / "dask", "--scheduler", cluster.scheduler_address, "--keys-file", str(keys)) as s, \
            httpx.Client(base_url=s.url, headers=auth("planner"), timeout=300) as http:
        t0 = time.perf_counter()
        remote = http.post("/v1/underapprox", json=batch).json()["results"]
        same = [a["lower_bound"] for a in local] == [b["lower_bound"] for b in remote]
        print(f"dask: 256-point batch in {time.perf_counter() - t0:.2f} s, bounds identical to the local pool's: "
              f"{same} (statuses {sorted({b['status'] for b in remote})}) -> {'PASS' if same else 'FAIL'}")
        t0 = time.perf_counter()
        r = http.post("/v1/reach_sets", json=reach(64))
        print(f"dask: reach set of 64 directions: {_status(r)} with {len(r.json().get('vertices', []))} vertices "
              f"in {time.perf_counter() - t0:.2f} s")
        t0 = time.perf_counter()
        r = http.post("/v1/underapprox", json=query("affine"))
        print(f"dask: affine query: {_status(r)}, bound {r.json()['results'][0]['lower_bound']:.4f} "
              f"in {time.perf_counter() - t0:.2f} s")
        ended, freed, after_s, code = cancel_job(http, reach(1024) | {"kind": "reach_set"}, 1.0)
        ok = freed <= 1.5 and after_s < 0.3 and code == 200
        print(f"dask: job cancel: cancelled after {ended:.2f} s, its workers free after {freed:.2f} s, the query "
              f"right after {after_s * 1000:.0f} ms -> {'PASS' if ok else 'FAIL'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=["mixed", "fair", "deadlines", "cancel", "dask"])
    ap.add_argument("--dask", action="store_true", help="also run the Dask part")
    ap.add_argument("--queries", type=int, default=60)
    args = ap.parse_args()
    parts = args.only or ["mixed", "fair", "deadlines", "cancel"] + (["dask"] if args.dask else [])
    print(f"python {platform.python_version()}, {platform.machine()}, 2 workers per lane")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp)
        keys = data / "keys"
        keys.write_text("".join(f"{name} {token}\n" for name, token in KEYS.items()))
        with ServerProcess(data / "local", "--workers", "2", "--keys-file", str(keys)) as server:
            assert server.proc is not None
            warm(server.url, "planner")
            if "mixed" in parts:
                mixed(server.url, args.queries)
            if "fair" in parts:
                fair(server.url, args.queries // 2)
            if "deadlines" in parts:
                deadlines(server.url, server.proc.pid)
            if "cancel" in parts:
                cancel(server.url, server.proc.pid)
            if "dask" in parts:
                dask(data, keys, server.url)


if __name__ == "__main__":
    main()
