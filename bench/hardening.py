"""The issue-10 reproductions as figures, one line per item, against live servers on loopback.

Run through ``python -m bench.reliability`` (which prints these lines after its own) or alone:
``python -m bench.hardening [--idle 10000]``.  Each line says what was sent and what came back;
times are wall-clock seconds on a shared, noisy machine.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import socket
import sqlite3
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import psutil

from service.testing.servers import (
    DI,
    X40_SLOW,
    LimitedServer,
    LiveServer,
    ServerProcess,
    big_system,
    di_request,
    healthz_worst,
    timed_request,
    wait_for,
)
from worker.engine.model.reference import as_request, chain_problem
from worker.engine.support.sizes import precompute_bytes
from worker.tasks.query import build_problem

__all__ = ["report"]

Say = Callable[[str], None]


def _timed(fn: Callable[[], httpx.Response]) -> tuple[httpx.Response, float]:
    t0 = time.monotonic()
    r = fn()
    return r, time.monotonic() - t0


def _memory(server: LiveServer, http: httpx.Client, say: Say, budget_mb: int) -> None:
    r, dt = _timed(lambda: http.post("/v1/underapprox", json=di_request("ftbu", min_points=1 << 24,
                                                                        max_points=1 << 24)))
    say(f"1 point sets: min_points 2^24 on the double integrator -> {r.status_code} "
        f"({r.json()['detail'][0]['field']}) in {dt:.2f} s (budget {budget_mb} MB; was a 500 or host OOM)")
    body = big_system(100, 100, 100) | {"method": "chance"}
    need = precompute_bytes(build_problem(body)) / 2**20
    r, dt = _timed(lambda: http.post("/v1/underapprox", json=body))
    say(f"2 precomputation: n = m = N = 100 ({len(json.dumps(body)) / 1e3:.0f} KB body) estimated {need:,.0f} MB "
        f"-> {r.status_code} ({r.json()['detail'][0]['field']}) in {dt:.2f} s; the cache holds at most "
        f"{budget_mb} MB per worker")
    body = di_request("dp", grid_spacing=0.002, input_spacing=0.5, return_value_function=True)
    r, dt = _timed(lambda: http.post("/v1/jobs", json=body))
    say(f"3 result size: DP value function at grid_spacing 0.002 -> {r.status_code} "
        f"({r.json()['detail'][0]['field']}): {r.json()['message'].split('(')[0].strip()}")
    reach = as_request(chain_problem(8, 1.5, 1.0), [0.0] * 8, method="chance")
    del reach["x0"]
    r, dt = _timed(lambda: http.post("/v1/reach_sets", json=reach | {"threshold": 0.3, "directions": 1024}))
    say(f"3 reach-set hull: 1024 directions in an 8-D slice -> {r.status_code} ({r.json()['detail'][0]['field']}) "
        f"in {dt:.2f} s (qhull alone took 94 s for its 3.5 million facets)")
    body["options"]["grid_spacing"] = 0.0025
    job = http.post("/v1/jobs", json=body).json()["id"]
    wait_for(lambda: http.get(f"/v1/jobs/{job}").json()["status"] not in ("queued", "running"), 300.0)
    got, dt = _timed(lambda: http.get(f"/v1/jobs/{job}"))
    with sqlite3.connect(server.settings.jobs_path) as db:
        stored = db.execute("SELECT length(result) FROM jobs WHERE id = ?", (job,)).fetchone()[0]
    worst, _ = healthz_worst(server.url, lambda: httpx.get(f"{server.url}/v1/jobs/{job}", timeout=120))
    say(f"3 result storage: the same at grid_spacing 0.0025 as a job: {len(got.content) / 2**20:.1f} MB of JSON "
        f"stored in {stored / 2**20:.1f} MB; one GET {dt:.2f} s; worst /healthz during 3 concurrent GETs "
        f"{worst:.3f} s (was 0.70 s and 0.54 s, stored as text, decoded and re-encoded per GET)")


def _loop(tmp: Path, http: httpx.Client, say: Say) -> None:
    bodies = {"x0 [['a','b']] * 200000": json.dumps(di_request("chance") | {"x0": [["a", "b"]] * 200_000}),
              "x0 [[0]] * 750000": json.dumps(di_request("chance") | {"x0": [[0]] * 750_000}, separators=(",", ":"))}
    seen = []
    with ServerProcess(tmp / "loop", "--workers", "1") as s:        # its clients in this process, not the server's
        for name, body in bodies.items():
            def post(body: str = body) -> httpx.Response:
                return httpx.post(s.url + "/v1/underapprox", content=body,
                                  headers={"content-type": "application/json"}, timeout=120)
            worst, answers = healthz_worst(s.url, post)
            seen.append(f"3 x {name} ({len(body) / 2**20:.1f} MB) -> {[a.status_code for a in answers]}, "
                        f"{max(len(a.content) for a in answers):,} bytes each at most, worst /healthz {worst:.3f} s")
    H = np.vstack([np.eye(4), -np.eye(4)])
    tube = {"system": {"A": np.eye(4).tolist(), "B": [[0.1]] * 4,
                       "disturbance": {"type": "gaussian", "mean": [0.0] * 4, "cov": (0.01 * np.eye(4)).tolist()}},
            "horizon": 1000, "input_set": {"lower": [-1.0], "upper": [1.0]},
            "tube": [{"H": H.tolist(), "g": [1.0 + 1e-3 * k] * 8} for k in range(1000)], "x0": [0.0] * 4,
            "method": "dp", "options": {"grid_spacing": 0.5}}
    r, dt = _timed(lambda: http.post("/v1/underapprox", json=tube))
    say(f"4 event loop: {'; '.join(seen)} (was 11.6 s, 51 MB, 19.8 s for the first; 2.1-2.6 s for the second "
        f"before the collector was paused while parsing); 1000-polytope DP tube -> {r.status_code} in {dt:.2f} s "
        f"(was 13.4 s)")


def _connections(tmp: Path, idle: int, say: Say) -> None:
    with LimitedServer(tmp / "conn", 4096, "--workers", "1") as s:
        socks = []
        for _ in range(idle):
            c = socket.create_connection(("127.0.0.1", s.port), timeout=10)
            c.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
            socks.append(c)
        try:
            times = []
            for _ in range(10):
                t0 = time.monotonic()
                ok = httpx.get(s.url + "/healthz", timeout=10).status_code == 200
                times.append(time.monotonic() - t0 if ok else float("inf"))
            try:
                big = str(httpx.get(s.url + "/healthz", headers={"X-Big": "a" * (10 << 20)}, timeout=30).status_code)
            except httpx.TransportError:
                big = "connection closed"
            many = httpx.get(s.url + "/healthz", headers=[(f"X-{i}", "1") for i in range(1000)], timeout=30)
        finally:
            for c in socks:
                c.close()
    say(f"5 connections: {idle:,} idle partial heads against a server with 4,096 file descriptors: /healthz "
        f"worst {max(times):.3f} s of 10; a 10 MB header -> {big}; 1,000 headers -> {many.status_code}")


def _deadlines(server: LiveServer, http: httpx.Client, say: Say) -> None:
    body = timed_request(2.0, x0=[[v + 0.01 * i for v in X40_SLOW] for i in range(32)])
    body["options"] |= {"mc_samples": 10_000_000}
    r, dt = _timed(lambda: http.post("/v1/underapprox", json=body))
    res = r.json()["results"]
    done = sum(q["lower_bound"] is not None for q in res)
    say(f"6 deadlines: 32 x0 at n = 40, time_limit_s 2, mc_samples 1e7 -> {r.status_code} in {dt:.2f} s, "
        f"{done} certified, {len(res) - done} status time_limit (was 504 at 12 s, all lost)")
    try:
        httpx.post(server.url + "/v1/underapprox", json=timed_request(60.0), timeout=1.0)
    except httpx.ReadTimeout:
        pass
    freed = wait_for(lambda: http.get("/readyz").json()["in_flight"] == 0, 30.0)
    time.sleep(3.0)      # the stopped worker's replacement starts (tasks queued meanwhile can wait long)
    jobs = [http.post("/v1/jobs", json=timed_request(20.0)).json()["id"] for _ in range(2)]
    wait_for(lambda: all(http.get(f"/v1/jobs/{j}").json()["status"] == "running" for j in jobs), 120.0)
    r, dt = _timed(lambda: http.post("/v1/underapprox", json=di_request("chance")))
    jobs.append(http.post("/v1/jobs", json=timed_request(20.0)).json()["id"])
    ready = http.get("/readyz").status_code
    for j in jobs:
        http.delete(f"/v1/jobs/{j}")
    # the stopped workers' replacements take a few seconds to start (measured ~4 s on this machine)
    back = wait_for(lambda: http.post("/v1/underapprox", json=di_request("chance")).status_code == 200, 120.0)
    say(f"7 abandoned work: a client gone after 1 s frees its worker {freed:.2f} s later; with both workers busy "
        f"a request waits {dt:.2f} s -> {r.status_code} {r.json().get('code')}; /readyz at capacity -> {ready}; "
        f"after cancelling the jobs a request succeeds again within {back:.1f} s (the replacement workers start)")


def _shutdown(tmp: Path, say: Say) -> None:
    answers: list[httpx.Response] = []
    with ServerProcess(tmp / "term", "--workers", "1", env={"REACHAVOID_SHUTDOWN_GRACE_S": "5"}) as s:
        client = threading.Thread(target=lambda: answers.append(
            httpx.post(s.url + "/v1/underapprox", json=timed_request(60.0), timeout=90)), daemon=True)
        client.start()
        wait_for(lambda: httpx.get(s.url + "/readyz").json()["in_flight"] == 1, 20.0)
        t0 = time.monotonic()
        s.terminate()
        term = time.monotonic() - t0
        client.join(10)
    got = " ".join(f"{r.status_code} {r.json().get('code')}" for r in answers) or "no answer"
    with ServerProcess(tmp / "kill", "--workers", "2") as s:
        assert s.proc is not None
        job = httpx.post(s.url + "/v1/jobs", json=timed_request(60.0)).json()["id"]
        wait_for(lambda: httpx.get(f"{s.url}/v1/jobs/{job}").json()["status"] == "running", 30.0)
        children = psutil.Process(s.proc.pid).children(recursive=True)
        t0 = time.monotonic()
        os.kill(s.proc.pid, signal.SIGKILL)
        _, alive = psutil.wait_procs(children, timeout=30)
        gone = time.monotonic() - t0
    say(f"8 shutdown: SIGTERM with a 60 s request in flight exits in {term:.2f} s (shutdown_grace_s 5; was > 70 s, "
        f"then 6.2-8.3 s), the request answered {got}; "
        f"after SIGKILL of the main process its {len(children)} helpers are gone in {gone:.2f} s "
        f"({len(alive)} left; was up to 610 s)")


def _valid_inputs(http: httpx.Client, say: Say) -> None:
    huge = {"lower": [-1.7e308, -1.7e308], "upper": [1.7e308, 1.7e308]}
    cases = {"fixed input ftbu": di_request("ftbu") | {"input_set": {"lower": [0.0], "upper": [0.0]}},
             "fixed input chance": di_request("chance") | {"input_set": {"lower": [0.0], "upper": [0.0]}},
             "tolerance 1e-160": di_request("ftbu", tolerance=1e-160, time_limit_s=3.0),
             "grid_spacing 1e-320": di_request("dp", grid_spacing=1e-320),
             "input_spacing 1e-320": di_request("dp", input_spacing=1e-320),
             "safe box +-1.7e308": di_request("dp") | {"safe_set": huge}}
    codes = {k: http.post("/v1/underapprox", json=b).status_code for k, b in cases.items()}
    say("9 valid input: " + ", ".join(f"{k} -> {v}" for k, v in codes.items()) + " (each was a 500)")
    body = di_request("dp", input_spacing=1.999)
    body["system"]["B"] = [[0.005] * 13, [0.1] * 13]
    body["input_set"] = {"lower": [-1.0] * 13, "upper": [1.0] * 13}
    r = http.post("/v1/underapprox", json=body)
    say(f"10 DP grid count: m = 13, input_spacing 1.999 -> {r.status_code}: "
        f"{r.json()['message'].split(',  over')[0].split(', over')[0]} (was counted as 8,192)")


def _retention(server: LiveServer, http: httpx.Client, say: Say) -> None:
    ids = []
    for i in range(6):
        ids.append(http.post("/v1/jobs", json=di_request("chance") | {"x0": [0.1, 0.9 - 0.01 * i]}).json()["id"])
        wait_for(lambda: http.get(f"/v1/jobs/{ids[-1]}").json()["status"] == "succeeded", 30.0)
    kept = sum(http.get(f"/v1/jobs/{j}").status_code == 200 for j in ids)
    systems = [copy.deepcopy(DI["system"]) for _ in range(3)]
    for k, sysm in enumerate(systems):
        sysm["disturbance"]["cov"][0][0] = 0.02 + 0.001 * k
    codes = [http.post("/v1/systems", json=s).status_code for s in systems]
    first = http.post("/v1/systems", json=systems[0]).json()["id"]
    deleted = http.delete(f"/v1/systems/{first}").status_code
    say(f"11 retention: 6 jobs with max_jobs {server.settings.max_jobs} -> {kept} kept; 3 systems with max_systems "
        f"{server.settings.max_systems} -> {codes}; DELETE -> {deleted}")
    r = httpx.post(server.url + "/underapprox/", json=di_request("chance"), headers={"Host": "evil.example"})
    schemes = "securitySchemes" in httpx.get(server.url + "/openapi.json").json().get("components", {})
    say(f"12 misc: POST /underapprox/ with Host evil.example -> {r.status_code}, Location "
        f"{r.headers.get('location')}; bearer auth declared without a token: {schemes}; lower-case scheme: see "
        "tests/test_hardening.py::test_12 (200)")


def report(tmp: Path, say: Say = print, idle: int = 10_000) -> None:
    """Print one line per issue-10 item."""
    budget = 2048
    def attempt(item: str, fn: Callable[..., None], *args: object) -> None:
        try:
            fn(*args)
        except Exception as exc:        # report the item as not measured, go on with the others
            say(f"{item}: not measured ({type(exc).__name__}: {exc})")

    with LiveServer(tmp / "hardening", workers=2, worker_memory_mb=budget, queue_size=1, max_queue_wait_s=2.0,
                    max_jobs=4, max_systems=2) as server, httpx.Client(base_url=server.url, timeout=120) as http:
        attempt("1-3", _memory, server, http, say, budget)
        attempt("4", _loop, tmp, http, say)
        attempt("6-7", _deadlines, server, http, say)
        attempt("9-10", _valid_inputs, http, say)
        attempt("11-12", _retention, server, http, say)
    attempt("5", _connections, tmp, idle, say)
    attempt("8", _shutdown, tmp, say)


if __name__ == "__main__":
    import argparse
    import tempfile
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--idle", type=int, default=10_000, help="idle partial connections for item 5")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        report(Path(d), idle=args.idle)
