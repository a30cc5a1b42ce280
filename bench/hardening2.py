"""The issue-20 reproductions (second hardening round) as figures, one line per item, against live servers
on loopback with the default limits.

Run through ``python -m bench.reliability`` (which prints these lines after issue 10's) or alone:
``python -m bench.hardening2``.  Times are wall-clock seconds on a shared, noisy machine.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import psutil

from service.testing.servers import ROOT, LiveServer, ServerProcess, di_request, free_port
from worker.engine.model.reference import as_request, cwh, double_integrator
from worker.engine.reach import coordinate_slice

__all__ = ["report"]

Say = Callable[[str], None]


def _store(tmp: Path, say: Say) -> None:
    fsize = 2 << 20
    server = ServerProcess(tmp / "fsize", "--workers", "2")
    server.cmd = ["prlimit", f"--fsize={fsize}:{fsize}", *server.cmd]
    body = di_request("dp", grid_spacing=0.003, return_value_function=True)
    with server as s, httpx.Client(base_url=s.url, timeout=30) as http:
        ids = [http.post("/v1/jobs", json=body).json()["id"] for _ in range(3)]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            jobs = [http.get(f"/v1/jobs/{j}").json() for j in ids]
            if all(j["status"] not in ("queued", "running") for j in jobs):
                break
            time.sleep(0.2)
        took = time.monotonic() - t0
        health, store = http.get("/healthz").status_code, http.get("/readyz").json().get("store")
    say(f"1 job store: 3 DP jobs with value functions (~9 MB of JSON each) under a 2 MB file-size limit -> "
        f"{[j['status'] + '/' + (j['error'] or {}).get('code', '') for j in jobs]} after {took:.1f} s, /healthz "
        f"{health}, /readyz store {store} (was: running forever, holding max_jobs)")


def _json(http: httpx.Client, say: Say) -> None:
    text = json.dumps(di_request("chance"))
    cases = {"int of 4,301 digits": text.replace('"horizon": 10', '"horizon": 1' + "0" * 4300),
             "nesting 60,000": "[" * 60_000 + "]" * 60_000,
             "duplicate key": text.replace('"horizon": 10', '"horizon": 10, "horizon": 5')}
    codes = {k: http.post("/v1/underapprox", content=v, headers={"content-type": "application/json"}).status_code
             for k, v in cases.items()}
    for kind in ("text/plain", "application/x-www-form-urlencoded"):
        codes[kind] = http.post("/v1/underapprox", content=text, headers={"content-type": kind}).status_code
    say("2, 7 odd JSON: " + ", ".join(f"{k} -> {v}" for k, v in codes.items()) + " (were 500, 500, 200 with "
        "the last value, 422 'a valid dictionary')")


def _five_hundreds(http: httpx.Client, say: Say) -> None:
    rng = np.random.default_rng(0)
    out = []
    for count, limit in ((256, 1.0), (1024, 2.0)):
        body = di_request("affine", time_limit_s=limit) | {"x0": rng.uniform(-0.8, 0.8, (count, 2)).tolist()}
        r = http.post("/v1/underapprox", json=body)
        statuses = sorted({q["status"] for q in r.json().get("results", [])})
        out.append(f"affine {count} x0 at {limit:g} s -> {r.status_code} {statuses}")
    reach = as_request(double_integrator(), [0.0, 0.0], method="chance")
    del reach["x0"]
    reach["safe_set"] = {"lower": [None, None], "upper": [None, None]}
    r = http.post("/v1/reach_sets", json=reach | {"threshold": 0.5, "directions": 6})
    answer = r.json().get("status", r.json().get("code"))
    out.append(f"reach set with S unbounded everywhere -> {r.status_code} {answer}")
    body = di_request("chance")
    body["safe_set"] = {"H": [[1e300, 0.0], [-1e300, 0.0], [0.0, 1e300], [0.0, -1e300]], "g": [1e300] * 4}
    r = http.post("/v1/underapprox", json=body)
    out.append(f"|x| <= 1 written with rows of 1e300 -> {r.status_code} bound "
               f"{r.json().get('results', [{}])[0].get('lower_bound')}")
    say("3, 4, 8 inputs that answered 500 or were refused: " + "; ".join(out))


def _vertices(http: httpx.Client, say: Say) -> None:
    E, f = coordinate_slice(4, {2: 0.0, 3: 0.0})
    body = as_request(cwh(), [0.0] * 4, method="ftbu")
    del body["x0"]
    body |= {"threshold": 0.8, "directions": 20, "slice": {"E": E.tolist(), "f": f.tolist()}}
    r = http.post("/v1/reach_sets", json=body)
    H, g = np.array(body["safe_set"]["H"]), np.array(body["safe_set"]["g"])
    xs = [np.array(v["x0"]) for v in r.json()["vertices"]]
    outside = sum(bool(np.any(H @ x > g)) for x in xs)
    say(f"9 reach-set vertices: CWH theta 0.8, vx = vy = 0, 20 directions (FTBU) -> {r.status_code}, {outside} of "
        f"{len(xs)} vertices with H x0 > g (exact comparison; was 3 of 20)")


def _stalled(tmp: Path, say: Say, count: int = 300) -> None:
    size = 4 << 20
    head = (f"POST /v1/underapprox HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            f"Content-Length: {size}\r\n\r\n").encode()
    with ServerProcess(tmp / "stall", "--workers", "1") as s:
        assert s.proc is not None
        server = psutil.Process(s.proc.pid)
        rss0 = peak = server.memory_info().rss
        t0 = time.monotonic()
        socks = []
        for _ in range(count):
            c = socket.create_connection(("127.0.0.1", s.port))
            c.setblocking(False)
            socks.append([c, memoryview(head + b" " * (size - 5)), None])
        query = None
        while time.monotonic() - t0 < 90 and any(item[2] is None for item in socks):
            for item in socks:
                c, rest, done = item
                if done is not None:
                    continue
                try:
                    if len(rest):
                        item[1] = rest[c.send(rest[: 1 << 20]):]
                    if c.recv(65536) is not None:
                        item[2] = time.monotonic() - t0
                except BlockingIOError:
                    pass
                except OSError:
                    item[2] = time.monotonic() - t0
            peak = max(peak, server.memory_info().rss)
            if query is None and time.monotonic() - t0 > 3:
                query = httpx.post(s.url + "/v1/underapprox", json=di_request("chance"), timeout=60).status_code
            time.sleep(0.01)
        closed = [d for _, _, d in socks if d is not None]
        for c, _, _ in socks:
            c.close()
        time.sleep(2.0)
        after = server.memory_info().rss
    in60 = sum(d <= 60 for d in closed)
    say(f"5 stalled bodies: {count} connections sending all but 5 bytes of a 4 MB body -> RSS {rss0 / 2**20:.0f} -> "
        f"peak {peak / 2**20:.0f} MB (+{(peak - rss0) / 2**20:.0f}), {after / 2**20:.0f} MB after they closed; "
        f"{in60} of {count} closed by the server within 60 s (last at {max(closed, default=0):.1f} s); a query "
        f"meanwhile -> {query} (was +2.5 GB held, never closed)")


def _startup(tmp: Path, say: Say) -> None:
    def start(data_dir: Path, port: int) -> tuple[int, float, str]:
        t0 = time.monotonic()
        run = subprocess.run([sys.executable, "-m", "service", "--port", str(port), "--data-dir", str(data_dir),
                              "--workers", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                             env={**os.environ, "REACHAVOID_LOG_LEVEL": "warning"})
        return run.returncode, time.monotonic() - t0, run.stderr.strip()

    corrupt = tmp / "corrupt"
    corrupt.mkdir()
    (corrupt / "jobs.sqlite3").write_bytes(os.urandom(20_000))
    a_file = tmp / "a-file"
    a_file.write_text("")
    out = []
    for name, (data_dir, port) in {"random-bytes store": (corrupt, free_port()),
                                    "data dir a file": (a_file, free_port())}.items():
        code, took, err = start(data_dir, port)
        out.append(f"{name} -> exit {code} in {took:.1f} s, {len(err.splitlines())} line")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        code, took, err = start(tmp / "ok", taken.getsockname()[1])
    out.append(f"port in use -> exit {code} in {took:.1f} s: {err!r}")
    say("6 startup: " + "; ".join(out) + " (were exit 3 after a traceback; the port after 16.8 s)")


def _warm(tmp: Path, say: Say) -> None:
    with ServerProcess(tmp / "warm", "--workers", "1") as s, httpx.Client(base_url=s.url, timeout=60) as http:
        first = {}
        for method in ("ftbu", "chance", "dp", "affine"):
            t = http.post("/v1/underapprox", json=di_request(method)).json()["timing"]
            first[method] = t["precompute_s"] + t["solve_s"]
    say("10 cold start: first query per method right after /readyz said ready (compute s): "
        + ", ".join(f"{k} {v:.3f}" for k, v in first.items()) + " (the first query was 2.2 s after an install)")


def _small(tmp: Path, say: Say) -> None:
    with LiveServer(tmp / "small", workers=1, max_jobs=2, token="t0k") as server, \
            httpx.Client(base_url=server.url, timeout=60, headers={"Authorization": "Bearer t0k"}) as http:
        ids = []
        for i in range(3):
            ids.append(http.post("/v1/jobs", json=di_request("chance") | {"x0": [0.1, 0.9 - 0.01 * i]}).json()["id"])
            while http.get(f"/v1/jobs/{ids[-1]}").json()["status"] != "succeeded":
                time.sleep(0.05)
        evicted = http.get(f"/v1/jobs/{ids[0]}").json()["message"]
        long = http.get("/v1/jobs/" + "a" * 7000).json()["message"]
        two = httpx.get(server.url + "/v1/jobs/" + ids[1], headers=[("Authorization", "Bearer x"),
                                                                   ("Authorization", "Bearer t0k")]).status_code
        reach = as_request(double_integrator(), [0.0, 0.0], method="chance")
        del reach["x0"]
        theta = http.post("/v1/reach_sets", json=reach | {"threshold": 0.9999999, "directions": 4}).json()["message"]
        scheme = http.get("/openapi.json").json()["components"]["securitySchemes"]["HTTPBearer"]["description"]
    say(f"11 small: evicted job -> {evicted!r}; a 7,000-character id -> a {len(long)}-character message; two "
        f"Authorization headers -> {two}; threshold 0.9999999 -> {theta.split(': ')[-1]!r}; OpenAPI bearer text: "
        f"{scheme!r}")


def report(tmp: Path, say: Say = print) -> None:
    """Print one line per issue-20 item."""
    def attempt(item: str, fn: Callable[..., None], *args: object) -> None:
        try:
            fn(*args)
        except Exception as exc:        # report the item as not measured, go on with the others
            say(f"{item}: not measured ({type(exc).__name__}: {exc})")

    with LiveServer(tmp / "round2", workers=2) as server, httpx.Client(base_url=server.url, timeout=120) as http:
        attempt("2, 7", _json, http, say)
        attempt("3, 4, 8", _five_hundreds, http, say)
        attempt("9", _vertices, http, say)
    attempt("1", _store, tmp, say)
    attempt("5", _stalled, tmp, say)
    attempt("6", _startup, tmp, say)
    attempt("10", _warm, tmp, say)
    attempt("11", _small, tmp, say)


if __name__ == "__main__":
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        report(Path(d))
