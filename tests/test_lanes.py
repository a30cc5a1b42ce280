"""Lanes, fair share per key and the cooperative stop, on a real server with real worker processes.

One server (1 interactive and 1 bulk worker, two API keys) serves every test here;
the figures of the issue (latencies under load, the deadline cases) are measured by
``python -m bench.lanes``, not asserted.
"""

from __future__ import annotations

import copy
import json
import os
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any, cast

import httpx
import pytest

from service.keys import read_keys
from service.scheduler import _Lane
from service.testing.servers import LiveServer, di_request, timed_request
from worker.engine.model.reference import as_request, chain_problem

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

KEYS = {"alice": "tok-alice-1", "bob": "tok-bob-2", "slow": "tok-slow-3"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    data = tmp_path_factory.mktemp("lanes")
    keys = data / "keys"
    keys.write_text("# name token limits\nalice tok-alice-1\nbob tok-bob-2 in_flight=2\nslow tok-slow-3 rate=1\n")
    with LiveServer(data, workers=1, interactive_workers=1, keys_file=keys, timeout_grace_s=10.0) as s:
        yield s


def _http(server: LiveServer, who: str) -> httpx.Client:
    return httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {KEYS[who]}"}, timeout=60)


def _wait(http: httpx.Client, job_id: str, statuses: tuple[str, ...], timeout: float = 60) -> dict[str, Any]:
    end = time.monotonic() + timeout
    while (job := http.get(f"/v1/jobs/{job_id}").json())["status"] not in statuses:
        assert time.monotonic() < end, job
        time.sleep(0.02)
    return job


def _started(job: dict[str, Any]) -> float:
    return datetime.fromisoformat(job["started_at"]).timestamp()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def _bulk(seconds: float) -> dict[str, Any]:
    """A batch of 4 n = 40 FTBU queries certifying until their time limit: predicted long (the bulk lane)."""
    body = timed_request(seconds)
    body["x0"] = [body["x0"]] * 4
    return body


def test_short_work_does_not_wait_behind_long_work(server: LiveServer) -> None:
    with _http(server, "alice") as alice, _http(server, "bob") as bob:
        long_job = alice.post("/v1/jobs", json=_bulk(8.0)).json()["id"]
        _wait(alice, long_job, ("running",))
        for _ in range(3):                    # the bulk lane's only worker is busy: these go past it
            t0 = time.perf_counter()
            answer = bob.post("/v1/underapprox", json=di_request("ftbu"))
            assert answer.status_code == 200 and time.perf_counter() - t0 < 5.0
            assert answer.json()["timing"]["queue_s"] < 1.0
        assert alice.get(f"/v1/jobs/{long_job}").json()["status"] == "running"
        alice.delete(f"/v1/jobs/{long_job}")


def test_clients_of_a_lane_are_served_round_robin(server: LiveServer) -> None:
    """alice queues 4 jobs in the interactive lane (one worker), then bob 1: bob's starts before alice's
    third (first come, first served would run it last)."""
    with _http(server, "alice") as alice, _http(server, "bob") as bob:
        ids = [alice.post("/v1/jobs", json=timed_request(0.4)).json()["id"] for _ in range(4)]
        _wait(alice, ids[0], ("running",))
        theirs = bob.post("/v1/jobs", json=timed_request(0.4)).json()["id"]
        jobs = [_wait(alice, i, ("succeeded",)) for i in ids]
        mine = _wait(bob, theirs, ("succeeded",))
    starts = sorted(_started(j) for j in jobs)
    assert _started(mine) < starts[2], (starts, _started(mine))
    assert starts[1] < _started(mine)          # after alice's second: she was in the ring before bob


def test_a_client_with_nothing_running_gets_the_next_free_worker(tmp_path: Path) -> None:
    """Two interactive workers, both running alice's jobs, two more of hers queued; then bob's: it takes the
    first worker that frees up (round-robin alone would give it to alice, ahead of bob in the ring)."""
    keys = tmp_path / "keys"
    keys.write_text("alice tok-alice-1\nbob tok-bob-2\n")
    with LiveServer(tmp_path, workers=1, interactive_workers=2, keys_file=keys) as s, \
            _http(s, "alice") as alice, _http(s, "bob") as bob:
        ids = [alice.post("/v1/jobs", json=timed_request(0.6)).json()["id"] for _ in range(4)]
        for i in ids[:2]:
            _wait(alice, i, ("running",))
        theirs = bob.post("/v1/jobs", json=timed_request(0.6)).json()["id"]
        jobs = [_wait(alice, i, ("succeeded",)) for i in ids]
        mine = _wait(bob, theirs, ("succeeded",))
    later = sorted(_started(j) for j in jobs)[2:]
    assert _started(mine) < later[0], (later, _started(mine))


def test_a_client_just_served_keeps_a_worker_in_reserve(tmp_path: Path) -> None:
    """Two interactive workers, a reserve of 3 s: bob's query ends, then alice queues two long jobs. Only
    one of hers starts while bob's reserve holds; bob's next job starts at once; once bob's second reserve
    lapses, alice's second job starts before her first ends (the reserve is not kept for ever)."""
    keys = tmp_path / "keys"
    keys.write_text("alice tok-alice-1\nbob tok-bob-2\n")
    with LiveServer(tmp_path, workers=1, interactive_workers=2, keys_file=keys, anticipate_s=3.0) as s, \
            _http(s, "alice") as alice, _http(s, "bob") as bob:
        assert bob.post("/v1/underapprox", json=di_request("ftbu")).status_code == 200
        ids = [alice.post("/v1/jobs", json=timed_request(8.0)).json()["id"] for _ in range(2)]
        first = _wait(alice, ids[0], ("running",))
        time.sleep(0.3)
        assert alice.get(f"/v1/jobs/{ids[1]}").json()["status"] == "queued"
        posted = time.time()
        theirs = _wait(bob, bob.post("/v1/jobs", json=timed_request(0.3)).json()["id"], ("succeeded",))
        assert _started(theirs) - posted < 0.5
        ended = datetime.fromisoformat(theirs["finished_at"]).timestamp()
        second = _wait(alice, ids[1], ("running", "succeeded"))
        assert ended + 2.5 < _started(second) < _started(first) + 8.0, (ended, _started(second), _started(first))


def test_the_reserve_remembers_only_the_clients_served_within_it() -> None:
    """A lane's memory of recently served clients stays as small as the reserve makes it: a client served
    more than ``anticipate_s`` ago is forgotten, however many distinct clients came before."""
    lane = _Lane("interactive", cast(Any, None), slots=2)
    for i in range(10_000):                       # one new client every millisecond for 10 s
        lane.just_served(f"c{i}", i * 0.001, 0.02)
    assert len(lane.ended) <= 21 and "c9999" in lane.ended and "c9000" not in lane.ended
    count, lapse = lane.reserved(10.0, 0.02)     # served at 9.981 ... 9.999 s: about 19 reserves, the first lapses
    assert 18 <= count <= 20 and 10.0 - 1e-9 <= lapse <= 10.001 + 1e-9    # at 10.001 s (float rounding aside)


def test_a_cancelled_job_stops_cooperatively_and_its_worker_lives_on(server: LiveServer) -> None:
    with _http(server, "alice") as alice:
        job_id = alice.post("/v1/jobs", json=timed_request(60.0)).json()["id"]
        _wait(alice, job_id, ("running",))
        time.sleep(0.5)
        pid = server.jobs.task_pid(job_id)
        assert pid is not None
        t0 = time.monotonic()
        assert alice.delete(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
        # the worker is free again at once (the issue asks 0.5 s; a loaded machine adds its slack), not replaced:
        # the same request again (so the same lane) runs on the same process
        again = alice.post("/v1/jobs", json=timed_request(60.0)).json()["id"]
        _wait(alice, again, ("running",))
        assert time.monotonic() - t0 < 5.0          # a kill would come only timeout_grace_s = 10 s later
        assert _alive(pid) and server.jobs.task_pid(again) == pid
        alice.delete(f"/v1/jobs/{again}")
        assert alice.post("/v1/underapprox", json=di_request("ftbu")).json()["results"][0]["lower_bound"] > 0.1


def test_dp_stops_inside_a_step_at_its_deadline(server: LiveServer) -> None:
    """Grid 0.005 with 1001 inputs: one value-iteration step takes several seconds."""
    body = di_request("dp", grid_spacing=0.005, input_spacing=0.002, time_limit_s=1.0)
    with _http(server, "alice") as alice:
        job_id = alice.post("/v1/jobs", json=body).json()["id"]
        _wait(alice, job_id, ("running",))
        pid = server.jobs.task_pid(job_id)
        job = _wait(alice, job_id, ("failed",))
    took = datetime.fromisoformat(job["finished_at"]).timestamp() - _started(job)
    assert job["error"]["code"] == "timeout" and "steps done" in job["error"]["message"]
    assert took < 1.0 + 1.5
    assert pid is not None and _alive(pid)


def _certify_plan(seconds: float) -> dict[str, Any]:
    """FTBU certifying a given plan of the n = 40 chain at tolerance 1e-5: pilots, then one final set sized for
    the whole time limit (seconds of weights; the point set alone is over 256 MB, so it is drawn piece by piece)."""
    return timed_request(seconds) | {"input_sequence": [[0.0]] * 10}


def _dp_4d() -> dict[str, Any]:
    """DP on the 4-D chain at grid 0.07 (3.7 million cells, near the server's max_dp_cells): seconds per step."""
    return as_request(chain_problem(4, 1.0, 0.5), [0.0] * 4, method="dp",
                      options={"grid_spacing": 0.07, "input_spacing": 1.0, "time_limit_s": 60.0})


@pytest.mark.parametrize(("body", "after_s"), [(_certify_plan(60.0), 3.0), (_dp_4d(), 1.5)],
                         ids=["ftbu-final-certificate", "dp-inside-a-step"])
def test_a_cancel_stops_a_long_computation_inside_and_its_worker_lives_on(
        server: LiveServer, body: dict[str, Any], after_s: float) -> None:
    """Cancelled inside FTBU's final certificate (one native call of tens of seconds before) or inside a DP
    value-iteration step, the job's worker is free again at once (the issue asks 0.5 s; a loaded machine adds
    its slack), not killed 10 s later: the same request runs next on the same process."""
    with _http(server, "alice") as alice:
        job_id = alice.post("/v1/jobs", json=body).json()["id"]
        _wait(alice, job_id, ("running",))
        time.sleep(after_s)
        pid = server.jobs.task_pid(job_id)
        assert pid is not None
        t0 = time.monotonic()
        assert alice.delete(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
        again = alice.post("/v1/jobs", json=body).json()["id"]
        _wait(alice, again, ("running",))
        assert time.monotonic() - t0 < 3.0 and server.jobs.task_pid(again) == pid and _alive(pid)
        alice.delete(f"/v1/jobs/{again}")


def test_a_final_certificate_past_its_deadline_answers_on_time_from_the_points_finished(server: LiveServer) -> None:
    """The final set outgrows its time limit (the pilots cannot predict what drawing its points costs): it
    stops at the deadline and the bound comes from the points finished; the worker lives on."""
    with _http(server, "alice") as alice:
        t0 = time.monotonic()
        r = alice.post("/v1/underapprox", json=_certify_plan(4.0))
        took = time.monotonic() - t0
        assert r.status_code == 200, r.text
        res = r.json()["results"][0]
        assert took < 4.0 + 1.5 and res["status"] == "time_limit" and res["bound_source"] == "sampled"
        assert 0.9 < res["lower_bound"] < res["estimate"] < 1.0 and res["samples"] % (8 * 256) == 0


def test_keys_authenticate_and_limit(server: LiveServer) -> None:
    assert httpx.post(server.url + "/v1/underapprox", json=di_request()).status_code == 401
    with _http(server, "slow") as slow:               # rate=1: a bucket of one request a second
        codes = [slow.post("/v1/underapprox", json=di_request()) for _ in range(3)]
        limited = [r for r in codes if r.status_code == 429]
        assert codes[0].status_code == 200 and limited
        assert limited[0].json()["code"] == "rate_limited" and int(limited[0].headers["retry-after"]) >= 1
    with _http(server, "bob") as bob:                 # in_flight=2
        running = [bob.post("/v1/jobs", json=timed_request(30.0)).json()["id"] for _ in range(2)]
        refused = bob.post("/v1/underapprox", json=di_request())
        assert refused.status_code == 429 and refused.json()["code"] == "too_many_in_flight"
        assert refused.headers["retry-after"] == "1"
        for job_id in running:
            bob.delete(f"/v1/jobs/{job_id}")
        _wait(bob, running[-1], ("cancelled",))
        time.sleep(0.2)
        assert bob.post("/v1/underapprox", json=di_request()).status_code == 200
    metrics = httpx.get(server.url + "/metrics").text
    assert 'reachavoid_key_requests_total{key="slow",status="429"}' in metrics
    assert 'reachavoid_key_computations_total{key="bob",lane="interactive"}' in metrics
    assert "tok-" not in metrics
    assert 'reachavoid_lane_tasks{lane="bulk",state="running"}' in metrics


def test_logs_name_the_key_never_the_token(server: LiveServer, caplog: pytest.LogCaptureFixture) -> None:
    from service.logs import JsonFormatter

    with caplog.at_level("INFO", logger="reachavoid.http"), _http(server, "alice") as alice:
        alice.post("/v1/underapprox", json=di_request())
        end = time.monotonic() + 5          # the access line is written just after the response is sent
        while not (records := [r for r in caplog.records if r.name == "reachavoid.http"]):
            assert time.monotonic() < end
            time.sleep(0.02)
    for record in records:
        line = json.loads(JsonFormatter().format(record))
        assert line["key"] == "alice" and "tok-alice" not in json.dumps(line)


def test_keys_file_errors_name_the_line(tmp_path: Path) -> None:
    path = tmp_path / "keys"
    path.write_text("a tok1\nb\n")
    with pytest.raises(ValueError, match="line 2"):
        read_keys(path)
    path.write_text("a tok1\nb tok1\n")
    with pytest.raises(ValueError, match="unique"):
        read_keys(path)
    path.write_text("a tok1 in_flight=0\n")
    with pytest.raises(ValueError, match="line 1"):
        read_keys(path)
    path.write_text("a tok1 in_flight=3 rate=2.5\n")
    (key,) = read_keys(path)
    assert (key.name, key.in_flight, key.rate) == ("a", 3, 2.5)


def test_without_keys_the_remote_address_is_the_client(tmp_path: Path) -> None:
    with LiveServer(tmp_path, workers=1, interactive_workers=1, key_max_in_flight=1) as s:
        body = copy.deepcopy(timed_request(30.0))
        with httpx.Client(base_url=s.url, timeout=60) as http:
            job_id = http.post("/v1/jobs", json=body).json()["id"]
            refused = http.post("/v1/underapprox", json=di_request())
            assert refused.status_code == 429
            http.delete(f"/v1/jobs/{job_id}")
        metrics = httpx.get(s.url + "/metrics").text
    assert 'reachavoid_key_computations_total{key="127.0.0.1",lane="interactive"} 1.0' in metrics
