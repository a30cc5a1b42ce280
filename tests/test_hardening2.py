"""The second hardening round (issue 20): each case against a real server, real workers and a real
SQLite file, as an attacker (or a full disk) would meet it."""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest

from service.offload import decode
from service.testing.servers import ROOT, LiveServer, ServerProcess, di_request, free_port
from worker.engine.model.reference import as_request, cwh, double_integrator
from worker.engine.model.sets import Polytope
from worker.engine.reach import coordinate_slice

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[httpx.Client]:
    with LiveServer(tmp_path_factory.mktemp("round2"), workers=1) as server, \
            httpx.Client(base_url=server.url, timeout=60) as http:
        yield http

# --- 5: stalled bodies --------------------------------------------------------------------------------


def _stalled(port: int, size: int) -> socket.socket:
    """A connection that sent a head announcing ``size`` bytes of body, and all of it but 5 bytes."""
    c = socket.create_connection(("127.0.0.1", port), timeout=10)
    c.sendall(f"POST /v1/underapprox HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              f"Content-Length: {size}\r\n\r\n".encode())
    c.settimeout(0.5)
    try:
        c.sendall(b" " * (size - 5))
    except (TimeoutError, OSError):        # refused meanwhile (the answer is read below)
        pass
    return c


def _answer(c: socket.socket, within: float) -> bytes:
    """What the server sent before closing the connection (b"" if it closed without a word)."""
    c.settimeout(within)
    out = b""
    try:
        while chunk := c.recv(65536):
            out += chunk
    except ConnectionResetError:
        pass
    return out


def test_5_stalled_bodies_are_capped_then_timed_out_and_a_query_still_answers(tmp_path: Path) -> None:
    """600 stalled 4 MB bodies took 2.5 GB of the main process, never released."""
    size = 1 << 20
    env = {"REACHAVOID_MAX_PENDING_BODY_BYTES": str(8 * size), "REACHAVOID_BODY_TIMEOUT_S": "1",
           "REACHAVOID_MIN_BODY_RATE": str(4 * size)}
    with ServerProcess(tmp_path, "--workers", "1", env=env) as s:
        assert s.proc is not None
        server = psutil.Process(s.proc.pid)
        rss0 = server.memory_info().rss
        t0 = time.monotonic()
        socks = [_stalled(s.port, size) for _ in range(20)]
        assert httpx.post(s.url + "/v1/underapprox", json=di_request("chance"), timeout=30).status_code == 200
        grown = server.memory_info().rss - rss0
        answers = [_answer(c, 10.0) for c in socks]
        elapsed = time.monotonic() - t0
        for c in socks:
            c.close()
    busy = [a for a in answers if a.startswith(b"HTTP/1.1 503")]
    slow = [a for a in answers if a.startswith(b"HTTP/1.1 408")]
    assert len(busy) == 12 and all(b"retry-after: 1" in a.lower() for a in busy)   # 8 bodies fit the cap
    assert len(slow) == 8 and b"body_timeout" in slow[0]
    assert elapsed < 8.0                      # 1 s + 1 MB at 4 MB/s, plus the query
    assert grown < 64 * 2**20


# --- 6: startup errors ----------------------------------------------------------------------------------


def _start(data_dir: Path, port: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service", "--port", str(port), "--data-dir", str(data_dir),
                           "--workers", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "REACHAVOID_LOG_LEVEL": "warning"})


def _one_line(run: subprocess.CompletedProcess[str]) -> str:
    assert run.returncode == 2, run.stderr
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1, run.stderr
    return run.stderr


@pytest.mark.parametrize("damage", ["random", "truncated"])
def test_6_a_corrupt_job_store_is_one_line_naming_the_file(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "jobs.sqlite3"
    if damage == "random":
        path.write_bytes(os.urandom(20_000))
    else:
        with sqlite3.connect(path) as db:
            db.execute("CREATE TABLE jobs (id TEXT PRIMARY KEY, result TEXT)")
            db.executemany("INSERT INTO jobs VALUES (?, ?)", [(str(i), "x" * 500) for i in range(2000)])
        os.truncate(path, path.stat().st_size // 2)
    t0 = time.monotonic()
    err = _one_line(_start(tmp_path, free_port()))
    assert str(path) in err and "move it away" in err and time.monotonic() - t0 < 20


def test_6_a_data_dir_that_is_a_file_and_a_port_in_use(tmp_path: Path) -> None:
    a_file = tmp_path / "data"
    a_file.write_text("")
    assert str(a_file) in _one_line(_start(a_file, free_port()))
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        t0 = time.monotonic()
        err = _one_line(_start(tmp_path / "ok", port))
    assert f":{port}" in err and "--port" in err
    assert time.monotonic() - t0 < 10          # before the pool starts (it was 16.8 s, after "ready")


# --- 1: a job store that cannot take the outcome ------------------------------------------------------


class _FileLimitedServer(ServerProcess):
    """``python -m service`` whose files may not grow past ``fsize`` bytes (a full disk, as ulimit -f)."""

    def __init__(self, data_dir: Path, fsize: int, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__(data_dir, *args, env=env)
        self.cmd = ["prlimit", f"--fsize={fsize}:{fsize}", *self.cmd]


def test_1_outcomes_the_store_cannot_take_fail_the_job_and_free_its_slot(tmp_path: Path) -> None:
    """Under ``ulimit -f`` DP jobs with value functions stayed ``running`` forever and held max_jobs."""
    body = di_request("dp", grid_spacing=0.006, return_value_function=True)     # ~1 MB stored
    with _FileLimitedServer(tmp_path, 512 << 10, "--workers", "2", env={"REACHAVOID_MAX_JOBS": "2"}) as s, \
            httpx.Client(base_url=s.url, timeout=30) as http:
        ids = [http.post("/v1/jobs", json=body).json()["id"] for _ in range(2)]
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:          # ~8 s each on a loaded machine
            jobs = [http.get(f"/v1/jobs/{j}").json() for j in ids]
            if all(j["status"] not in ("queued", "running") for j in jobs):
                break
            time.sleep(0.2)
        assert [j["status"] for j in jobs] == ["failed"] * 2, jobs
        assert all(j["error"]["code"] == "store_error" for j in jobs)
        assert http.get("/healthz").status_code == 200
        assert http.get("/readyz").json()["store"] == "degraded"
        small = http.post("/v1/jobs", json=di_request("chance"))      # the slots are free again
        assert small.status_code == 202
        while http.get(f"/v1/jobs/{small.json()['id']}").json()["status"] in ("queued", "running"):
            time.sleep(0.1)
        assert http.get(f"/v1/jobs/{small.json()['id']}").json()["status"] == "succeeded"
        assert http.get("/readyz").json()["store"] == "ok"          # a write succeeded again


# --- 2, 7: odd JSON, duplicate keys, bodies that are not JSON -------------------------------------------


def _post(http: httpx.Client, text: str | bytes, kind: str = "application/json") -> httpx.Response:
    return http.post("/v1/underapprox", content=text, headers={"content-type": kind})


@pytest.mark.parametrize("route", ["/v1/underapprox", "/v1/reach_sets", "/v1/jobs", "/v1/systems"])
def test_2_huge_integers_and_deep_nesting_are_422_naming_the_body(live: httpx.Client, route: str) -> None:
    body = json.dumps(di_request("chance"))
    for text in (body.replace('"horizon": 10', '"horizon": 1' + "0" * 4300), "[" * 60_000 + "]" * 60_000,
                 body.replace('"method": "chance"', '"method": "chance", "deep": ' + "[" * 5000 + "]" * 5000)):
        r = live.post(route, content=text, headers={"content-type": "application/json"})
        assert r.status_code == 422, (route, r.text[:300])
        assert r.json()["detail"][0]["field"] == "body" and "not valid JSON" in r.json()["message"]


def test_7_a_key_given_twice_is_422(live: httpx.Client) -> None:
    body = json.dumps(di_request("chance"))
    assert '"horizon": 10' in body
    r = _post(live, body.replace('"horizon": 10', '"horizon": 10, "horizon": 5'))
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "duplicate_key"
    assert "'horizon'" in r.json()["message"]
    nested = body.replace('"type": "gaussian"', '"type": "gaussian", "type": "gaussian"')
    assert _post(live, nested).status_code == 422
    # strings that look like keys are not keys: a colon right after a quote, escaped quotes, nesting
    text = b'{"a": ":", "b": ["x\\":", {"a": ":a"}], "c" : {"c": {}}}'
    assert decode(text) == json.loads(text)


@pytest.mark.parametrize("kind", ["text/plain", "application/x-www-form-urlencoded", "multipart/form-data"])
def test_7_a_body_that_is_not_json_is_415(live: httpx.Client, kind: str) -> None:
    r = _post(live, json.dumps(di_request("chance")), kind)
    assert r.status_code == 415 and r.json()["code"] == "unsupported_media_type"
    assert _post(live, json.dumps(di_request("chance")), "application/json; charset=utf-8").status_code == 200


# --- 3, 4, 8, 9: inputs that answered 500, a scale refused as empty, vertices just outside S ------------


def test_3_an_affine_batch_under_a_tight_limit_answers(live: httpx.Client) -> None:
    """256 x0 with time_limit_s 1: each x0's share ran out before its open-loop plan, then a 500."""
    rng = np.random.default_rng(0)
    body = di_request("affine", time_limit_s=1.0) | {"x0": rng.uniform(-0.8, 0.8, (256, 2)).tolist()}
    r = live.post("/v1/underapprox", json=body)
    assert r.status_code == 200, r.text[:300]
    results = r.json()["results"]
    assert len(results) == 256 and {q["status"] for q in results} <= {"optimal", "time_limit"}
    assert all(q["lower_bound"] is None or 0.0 <= q["lower_bound"] <= 1.0 for q in results)


def test_4_a_reach_set_in_a_safe_set_unbounded_everywhere_answers(live: httpx.Client) -> None:
    body = as_request(double_integrator(), [0.0, 0.0], method="chance")
    del body["x0"]
    body["safe_set"] = {"lower": [None, None], "upper": [None, None]}
    r = live.post("/v1/reach_sets", json=body | {"threshold": 0.5, "directions": 6})
    assert r.status_code in (200, 422), r.text[:300]


def test_8_a_badly_scaled_polytope_is_the_set_it_describes(live: httpx.Client) -> None:
    """|x1| <= 1, |x2| <= 1 written with rows of 1e300: refused as empty."""
    body = di_request("chance")
    big = 1e300
    body["safe_set"] = {"H": [[big, 0.0], [-big, 0.0], [0.0, big], [0.0, -big]], "g": [big] * 4}
    r = live.post("/v1/underapprox", json=body)
    plain = live.post("/v1/underapprox", json=di_request("chance")).json()["results"][0]["lower_bound"]
    assert r.status_code == 200, r.text[:300]
    assert r.json()["results"][0]["lower_bound"] == pytest.approx(plain, abs=0.02)
    tiny = Polytope(np.array([[1e-300, 0.0], [-1e-300, 0.0]]), np.array([1e-300, 1e-300]))
    assert tiny.bounding_box().upper[0] == 1.0 and not tiny.is_empty()     # the scaling is exact


def test_9_reach_set_vertices_satisfy_the_safe_set_exactly(live: httpx.Client) -> None:
    """CWH, theta 0.8, vx = vy = 0, 20 directions: 3 vertices lay outside S by 3e-17 to 1.1e-16."""
    E, f = coordinate_slice(4, {2: 0.0, 3: 0.0})
    body = as_request(cwh(), [0.0] * 4, method="chance")
    del body["x0"]
    body |= {"threshold": 0.8, "directions": 20, "slice": {"E": E.tolist(), "f": f.tolist()}}
    r = live.post("/v1/reach_sets", json=body)
    assert r.status_code == 200, r.text[:300]
    H, g = np.array(body["safe_set"]["H"]), np.array(body["safe_set"]["g"])
    vertices = [v["x0"] for v in r.json()["vertices"]]
    assert len(vertices) >= 10
    for x in vertices:
        assert np.all(H @ np.array(x) <= g)                                   # numpy's order
        assert all(sum(h * v for h, v in zip(row, x, strict=True)) <= b      # and left to right
                   for row, b in zip(body["safe_set"]["H"], body["safe_set"]["g"], strict=True))


# --- 11: the smaller ones ---------------------------------------------------------------------------------


def test_11_evicted_jobs_long_ids_two_authorization_headers(tmp_path: Path) -> None:
    with LiveServer(tmp_path, workers=1, max_jobs=2, token="s3cret") as server, \
            httpx.Client(base_url=server.url, timeout=60, headers={"Authorization": "Bearer s3cret"}) as http:
        ids = []
        for i in range(3):
            ids.append(http.post("/v1/jobs", json=di_request("chance") | {"x0": [0.1, 0.9 - 0.01 * i]}).json()["id"])
            while http.get(f"/v1/jobs/{ids[-1]}").json()["status"] != "succeeded":
                time.sleep(0.05)
        gone = http.get(f"/v1/jobs/{ids[0]}")
        assert gone.status_code == 404 and "evicted at 20" in gone.json()["message"]
        assert "evicted" not in http.get("/v1/jobs/" + "0" * 32).json()["message"]
        long = http.get("/v1/jobs/" + "a" * 7000)
        assert long.status_code == 404 and len(long.json()["message"]) < 200
        assert len(http.delete("/v1/systems/" + "b" * 7000).json()["message"]) < 200
        two = httpx.get(server.url + "/v1/jobs/" + ids[1], headers=[("Authorization", "Bearer wrong"),
                                                                   ("Authorization", "Bearer s3cret")])
        assert two.status_code == 400 and "Authorization" in two.json()["message"]
        scheme = http.get("/openapi.json").json()["components"]["securitySchemes"]["HTTPBearer"]["description"]
        assert "--token-file" in scheme and "`--token`" not in scheme


def test_11_a_threshold_close_to_one_is_reported_as_given(live: httpx.Client) -> None:
    body = as_request(double_integrator(), [0.0, 0.0], method="chance")
    del body["x0"]
    r = live.post("/v1/reach_sets", json=body | {"threshold": 0.9999999, "directions": 4})
    assert r.status_code == 200 and r.json()["status"] == "empty"
    assert "< 0.9999999" in r.json()["message"] and "< 1" not in r.json()["message"]


# --- 10: warm workers before ready ----------------------------------------------------------------------


def test_10_the_first_query_after_ready_pays_no_kernel_loading(tmp_path: Path) -> None:
    """After an install /readyz said ready at 26 s, then the first query took 2.2 s (solve_s 2.18: kernels
    loaded in the worker on first use).  Ready now means warm: a fresh server's first query of each
    cheap method solves in well under that."""
    with LiveServer(tmp_path, workers=1) as server, httpx.Client(base_url=server.url, timeout=60) as http:
        end = time.monotonic() + 120
        while http.get("/readyz").status_code != 200:
            assert time.monotonic() < end, "never ready"
            time.sleep(0.05)
        for method in ("ftbu", "chance"):
            r = http.post("/v1/underapprox", json=di_request(method))
            assert r.status_code == 200, r.text[:300]
            assert r.json()["timing"]["solve_s"] < 0.3, (method, r.json()["timing"])
