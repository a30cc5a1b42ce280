"""The HTTP layer in-process (an inline executor, no worker processes): responses, error mapping,
auth, CORS, request ids, metrics, the job store across restarts, settings, and OpenAPI drift."""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import socket
import sqlite3
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pytest
from fastapi import APIRouter, Depends, FastAPI, Header, Request, Response
from fastapi.responses import JSONResponse
from fastapi.testclient import TestClient
from pydantic import BaseModel

import service.__main__ as cli
from service import openapi
from service.app import create_app
from service.jobs import JobStore
from service.models import Options as OptionsModel
from service.offload import JSONBodyRoute, Offload, _direct_call
from service.settings import Settings
from service.testing.servers import InlineExecutor, di_request, free_port
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.problem import Options, TimeLimitExceeded
from worker.execution import Task, TaskTimeout, WorkerDied
from worker.tasks.query import plain


def _app(tmp_path: Path, outcome: Any = None, **settings: Any) -> TestClient:
    return TestClient(create_app(Settings(data_dir=tmp_path, **settings), executor=InlineExecutor(outcome)))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with _app(tmp_path) as c:
        yield c


def _raises(exc: BaseException) -> Any:
    def outcome(fn: Any, payload: Any) -> Any:
        raise exc
    return outcome


# --- responses -------------------------------------------------------------------------------


def test_underapprox_response_shape(client: TestClient) -> None:
    response = client.post("/v1/underapprox", json=di_request("chance"))
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["method"] == "chance"
    (res,) = body["results"]
    assert res["x0"] == [0.1, 0.9]
    assert res["status"] == "optimal"
    assert res["bound_source"] == "boole"
    assert 0.1 < res["lower_bound"] <= res["chance_bound"] + 1e-12 < 0.2
    assert len(res["input_sequence"]) == 10 and all(len(u) == 1 and -1 <= u[0] <= 1 for u in res["input_sequence"])
    assert set(body["timing"]) == {"queue_s", "precompute_s", "solve_s", "total_s"}
    assert all(v >= 0 for v in body["timing"].values())
    assert set(body["cache"]) == {"hit", "key"} and len(body["cache"]["key"]) >= 16
    for key in ("estimate", "std_error", "message", "samples", "iterations", "mc_estimate", "mc_std_error",
                "value", "first_input", "solve_s"):
        assert key in res


@pytest.mark.slow
def test_alias_path_gives_the_same_answer(client: TestClient) -> None:
    a = client.post("/v1/underapprox", json=di_request("chance")).json()
    b = client.post("/underapprox", json=di_request("chance")).json()
    strip = [{k: v for k, v in r.items() if k != "solve_s"} for r in a["results"] + b["results"]]
    assert strip[0] == strip[1]


@pytest.mark.slow
def test_batch_and_tube_form(client: TestClient) -> None:
    body = di_request("chance")
    body["x0"] = [[0.1, 0.9], [-0.1, -0.9], [2.0, 0.0]]
    body["tube"] = [body.pop("safe_set")] * 9 + [body.pop("target_set")]
    results = client.post("/v1/underapprox", json=body).json()["results"]
    assert [r["x0"] for r in results] == body["x0"]
    assert results[0]["lower_bound"] == pytest.approx(results[1]["lower_bound"], rel=1e-9)   # x -> -x symmetry
    assert results[2]["lower_bound"] == 0.0   # starts outside every set of the tube


def test_plain_results_never_carry_nan_or_infinity() -> None:
    out = plain({"a": float("nan"), "b": [np.inf, np.float64(1.5)], "c": np.array([[1, 2]]),
                       "d": np.bool_(True), "e": (np.int64(3), -math.inf)})
    assert out == {"a": None, "b": [None, 1.5], "c": [[1, 2]], "d": True, "e": [3, None]}
    assert json.dumps(out, allow_nan=False)
    nested = plain({"f": collections.OrderedDict(x=np.float64("nan")), "g": collections.namedtuple("T", "p")(np.inf)})
    assert nested == {"f": {"x": None}, "g": [None]}         # subclasses of dict and tuple too
    assert json.dumps(nested, allow_nan=False)


def test_api_options_match_the_engine_options() -> None:
    api = OptionsModel().model_dump()
    engine = dataclasses.asdict(Options())
    assert set(api) <= set(engine)
    assert {k: engine[k] for k in api} == api


# --- error mapping ---------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("exc,status,code", [
    (TaskTimeout(3.0), 504, "timeout"),
    (TimeLimitExceeded("the DP did not finish within time_limit_s = 1 s"), 504, "timeout"),
    (WorkerDied(-9), 500, "worker_died"),
    (RuntimeError("boom: secret internals"), 500, "compute_error"),
    (InvalidProblem("options.grid_spacing", "the grid is too large (10 GB)"), 422, "validation_error"),
    (ValueError("options.grid_spacing: secret internals"), 500, "compute_error"),   # only InvalidProblem is a 422
])
def test_worker_failures_map_to_clear_errors(tmp_path: Path, exc: BaseException, status: int, code: str) -> None:
    with _app(tmp_path, _raises(exc)) as c:
        response = c.post("/v1/underapprox", json=di_request("chance"))
    assert response.status_code == status
    body = response.json()
    assert body["code"] == code
    assert body["request_id"] == response.headers["x-request-id"]
    assert "Traceback" not in response.text and "secret internals" not in response.text
    if status == 422:
        assert body["detail"][0]["field"] == "options.grid_spacing"
    if code == "worker_died":
        assert "signal 9" in body["message"]


class _StuckExecutor(InlineExecutor):
    """A backend whose tasks never end (each keeps its worker busy)."""

    def submit(self, fn: Any, payload: Any, **kwargs: Any) -> Task:
        return Task(kwargs.get("task_id") or "stuck")


@pytest.mark.slow
def test_queue_full_is_503_with_retry_after(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, workers=1, queue_size=0, retry_after_s=2)
    with TestClient(create_app(settings, executor=_StuckExecutor())) as c:
        assert c.post("/v1/jobs", json=di_request("chance")).status_code == 202     # the one slot, for good
        for path in ("/v1/underapprox", "/v1/jobs"):
            response = c.post(path, json=di_request("chance"))
            assert response.status_code == 503
            assert response.headers["retry-after"] == "2"
            assert response.json()["code"] == "queue_full"
        metrics = c.get("/metrics").text
    assert 'reachavoid_rejections_total{reason="overloaded"} 2.0' in metrics


@pytest.mark.slow
def test_an_unexpected_exception_is_a_bare_500(tmp_path: Path) -> None:
    app = create_app(Settings(data_dir=tmp_path), executor=InlineExecutor())

    def broken_submit(*args: Any, **kwargs: Any) -> Any:
        raise KeyError("internal detail")
    app.state.compute.executor.submit = broken_submit      # the service's own scheduler breaks
    with TestClient(app, raise_server_exceptions=False) as c:
        response = c.post("/v1/underapprox", json=di_request("chance"), headers={"X-Request-ID": "req-42"})
    assert response.status_code == 500
    assert response.json() == {"code": "internal_error", "request_id": "req-42",
                               "message": "internal error; the server log has details under request id req-42"}
    assert response.headers["x-request-id"] == "req-42"


@pytest.mark.slow
def test_unknown_route_and_job(client: TestClient) -> None:
    assert client.get("/nope").json()["code"] == "not_found"
    response = client.get("/v1/jobs/does-not-exist")
    assert response.status_code == 404 and response.json()["code"] == "not_found"
    assert client.delete("/v1/jobs/does-not-exist").status_code == 404


# --- request ids, auth, CORS -----------------------------------------------------------------


@pytest.mark.slow
def test_request_id_is_echoed_or_generated(client: TestClient) -> None:
    assert client.get("/healthz", headers={"X-Request-ID": "abc-123"}).headers["x-request-id"] == "abc-123"
    generated = client.get("/healthz").headers["x-request-id"]
    assert len(generated) == 32 and int(generated, 16) >= 0
    assert client.get("/healthz", headers={"X-Request-ID": "x" * 500}).headers["x-request-id"] != "x" * 500


@pytest.mark.slow
def test_auth_off_by_default(client: TestClient) -> None:
    assert client.post("/v1/underapprox", json=di_request("chance")).status_code == 200


@pytest.mark.slow
def test_bearer_token_when_configured(tmp_path: Path) -> None:
    with _app(tmp_path, token="s3cret") as c:
        for method, path in (("POST", "/v1/underapprox"), ("POST", "/underapprox"), ("POST", "/v1/jobs"),
                             ("GET", "/v1/jobs/x"), ("DELETE", "/v1/jobs/x"), ("POST", "/v1/systems"),
                             ("GET", "/v1/systems/x")):
            response = c.request(method, path, json=di_request("chance"))
            assert response.status_code == 401, path
            assert response.headers["www-authenticate"] == "Bearer"
            assert response.json()["code"] == "unauthorized"
        wrong = c.post("/v1/underapprox", json=di_request("chance"), headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401
        right = c.post("/v1/underapprox", json=di_request("chance"), headers={"Authorization": "Bearer s3cret"})
        assert right.status_code == 200
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json", "/docs"):
            assert c.get(path).status_code == 200, path


@pytest.mark.slow
def test_cors_off_by_default_and_configurable(tmp_path: Path) -> None:
    preflight = {"Origin": "https://planner.example", "Access-Control-Request-Method": "POST"}
    with _app(tmp_path) as c:
        assert "access-control-allow-origin" not in c.options("/v1/underapprox", headers=preflight).headers
    with _app(tmp_path, cors_origins=["https://planner.example"], token="t") as c:
        response = c.options("/v1/underapprox", headers=preflight)
        assert response.status_code == 200
        assert response.headers["access-control-allow-origin"] == "https://planner.example"


# --- health, metrics -------------------------------------------------------------------------


@pytest.mark.slow
def test_health_ready_metrics(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    settings = client.app.state.settings   # type: ignore[attr-defined]
    assert client.get("/readyz").json() == {"status": "ready", "workers": 1, "in_flight": 0,
                                            "capacity": settings.workers + settings.queue_size, "store": "ok"}
    client.post("/v1/underapprox", json=di_request("chance"))
    client.post("/v1/underapprox", json=di_request("chance"))
    client.post("/v1/underapprox", json={"horizon": 0})
    text = client.get("/metrics").text
    lookups = [float(line.split()[-1]) for line in text.splitlines()
               if line.startswith("reachavoid_cache_lookups_total{")]
    assert sum(lookups) == 2.0
    for line in ('reachavoid_rejections_total{reason="invalid"} 1.0',
                 'reachavoid_http_request_duration_seconds_count{method="POST",route="/v1/underapprox",'
                 'status="200"} 2.0',
                 'reachavoid_compute_seconds_count{method="chance"} 2.0',
                 "reachavoid_queue_depth 0.0"):
        assert line in text, line


@pytest.mark.slow
def test_not_ready_before_start(tmp_path: Path) -> None:
    ex = InlineExecutor()
    with TestClient(create_app(Settings(data_dir=tmp_path), executor=ex)) as c:
        ex.running = False
        response = c.get("/readyz")
    assert response.status_code == 503 and response.json()["status"] == "not_ready"


# --- jobs and the store ----------------------------------------------------------------------


@pytest.mark.slow
def test_job_lifecycle_in_process(client: TestClient) -> None:
    response = client.post("/v1/jobs", json=di_request("chance"))
    assert response.status_code == 202
    job_id = response.json()["id"]
    assert response.headers["location"] == f"/v1/jobs/{job_id}"
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "succeeded" and job["progress"] == 1.0 and job["error"] is None
    assert job["result"]["results"][0]["lower_bound"] > 0.1
    assert client.delete(f"/v1/jobs/{job_id}").json()["status"] == "succeeded"   # finished: unchanged


@pytest.mark.slow
def test_failed_job_records_the_error(tmp_path: Path) -> None:
    with _app(tmp_path, _raises(WorkerDied(-9))) as c:
        job_id = c.post("/v1/jobs", json=di_request("chance")).json()["id"]
        job = c.get(f"/v1/jobs/{job_id}").json()
    assert job["status"] == "failed" and job["result"] is None
    assert job["error"]["code"] == "worker_died"


@pytest.mark.slow
def test_restart_keeps_finished_jobs_and_interrupts_unfinished_ones(tmp_path: Path) -> None:
    with _app(tmp_path) as c:
        done = c.post("/v1/jobs", json=di_request("chance")).json()["id"]
    store = JobStore(Settings(data_dir=tmp_path).jobs_path)   # a crashed run left these behind
    store.create("was-running", "ftbu", None)
    store.start("was-running")
    store.create("was-queued", "dp", None)
    store.close()
    with _app(tmp_path) as c:
        assert c.get(f"/v1/jobs/{done}").json()["status"] == "succeeded"
        for job_id in ("was-running", "was-queued"):
            job = c.get(f"/v1/jobs/{job_id}").json()
            assert job["status"] == "interrupted", job
            assert job["error"]["code"] == "interrupted"
    with sqlite3.connect(tmp_path / "jobs.sqlite3") as db:
        assert db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 3


# --- registered systems ----------------------------------------------------------------------


@pytest.mark.slow
def test_register_a_system_and_refer_to_it(tmp_path: Path) -> None:
    inline = di_request("chance")
    with _app(tmp_path) as c:
        response = c.post("/v1/systems", json=inline["system"])
        assert response.status_code == 201, response.text
        system_id = response.json()["id"]
        assert system_id.startswith("sys_") and response.headers["location"] == f"/v1/systems/{system_id}"
        assert c.post("/v1/systems", json=inline["system"]).json()["id"] == system_id      # content-addressed
        assert c.get(f"/v1/systems/{system_id}").json()["system"]["A"] == [[1.0, 0.1], [0.0, 1.0]]
        by_id = c.post("/v1/underapprox", json=inline | {"system": system_id}).json()
        direct = c.post("/v1/underapprox", json=inline).json()
        assert by_id["results"][0]["lower_bound"] == direct["results"][0]["lower_bound"]
        assert by_id["cache"]["key"] == direct["cache"]["key"]
        job = c.post("/v1/jobs", json=inline | {"system": system_id}).json()
        assert c.get(f"/v1/jobs/{job['id']}").json()["status"] == "succeeded"
    with _app(tmp_path) as c:                     # kept across restarts
        assert c.get(f"/v1/systems/{system_id}").status_code == 200


@pytest.mark.slow
def test_registered_system_errors(client: TestClient) -> None:
    unknown = client.post("/v1/underapprox", json=di_request("chance") | {"system": "sys_" + "0" * 24})
    assert unknown.status_code == 422 and unknown.json()["detail"][0]["field"] == "system"
    assert "no registered system" in unknown.json()["message"]
    malformed = client.post("/v1/underapprox", json=di_request("chance") | {"system": "not-an-id"})
    assert malformed.status_code == 422 and malformed.json()["detail"][0]["field"] == "system"
    system = di_request("chance")["system"]
    system["disturbance"]["cov"] = [[0.01, 0.0], [0.0, -0.01]]
    bad = client.post("/v1/systems", json=system)
    assert bad.status_code == 422 and bad.json()["detail"][0]["field"] == "system.disturbance.cov"
    assert client.get("/v1/systems/sys_nope").status_code == 404


# --- settings, command line, OpenAPI ---------------------------------------------------------


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REACHAVOID_WORKERS", "3")
    monkeypatch.setenv("REACHAVOID_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("REACHAVOID_TOKEN", "")
    monkeypatch.setenv("REACHAVOID_MAX_BATCH", "7")
    s = Settings()
    assert (s.workers, s.cors_origins, s.token, s.max_batch) == (3, ["https://a.example", "https://b.example"],
                                                                 None, 7)


def test_command_line_flags_override_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("REACHAVOID_PORT", "9999")
    monkeypatch.setenv("REACHAVOID_WORKERS", "5")
    seen: dict[str, Any] = {}

    class FakeServer:
        def __init__(self, config: Any, app: Any) -> None:
            seen.update(host=config.host, port=config.port, settings=app.state.settings)

        def run(self, sockets: list[socket.socket]) -> None:
            seen["bound"] = sockets[0].getsockname()[1]
            for sock in sockets:
                sock.close()
    monkeypatch.setattr(cli, "Server", FakeServer)
    monkeypatch.setattr(cli, "configure_logging", lambda *a: None)
    (tmp_path / "token").write_text("tok\n")
    port = free_port()
    cli.main(["--port", str(port), "--data-dir", str(tmp_path), "--token-file", str(tmp_path / "token"),
              "--host", "0.0.0.0"])
    s = seen["settings"]
    assert (seen["host"], seen["port"], s.workers, s.data_dir, s.token.get_secret_value()) == (
        "0.0.0.0", port, 5, tmp_path, "tok")
    assert seen["bound"] == port          # bound before the app (and its pool) starts
    with pytest.raises(SystemExit):
        cli.main(["--workers", "0"])


@pytest.mark.slow
def test_committed_openapi_document_matches_the_app() -> None:
    assert openapi.PATH.exists(), "run python -m service.openapi"
    assert openapi.PATH.read_text() == openapi.render(), "openapi/openapi.json drifted: run python -m service.openapi"
    assert openapi.main(["--check"]) == 0


@pytest.mark.slow
def test_openapi_documents_the_contract() -> None:
    doc = openapi.document()
    paths = doc["paths"]
    assert {"/v1/underapprox", "/underapprox", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/systems",
            "/v1/systems/{system_id}", "/healthz", "/readyz", "/metrics"} <= set(paths)
    assert set(paths["/v1/jobs/{job_id}"]) == {"get", "delete"}
    solve = paths["/v1/underapprox"]["post"]
    assert {"200", "413", "422", "503", "504"} <= set(solve["responses"])
    schemas = doc["components"]["schemas"]
    conf = schemas["Options"]["properties"]["confidence"]
    assert (conf["minimum"], conf["maximum"]) == (0.5, 0.999999)
    assert schemas["UnderapproxRequest"]["properties"]["horizon"]["minimum"] == 1
    assert "QueryResult" in schemas and "lower_bound" in schemas["QueryResult"]["properties"]
    assert "securitySchemes" not in doc.get("components", {})       # no token configured: no auth declared
    secured = create_app(Settings(token="t", data_dir=Path(tempfile.mkdtemp()))).openapi()
    assert secured["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_readme_documents_every_setting() -> None:
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text() + (root / "docs" / "operations.md").read_text()
    for name in Settings.model_fields:
        assert f"`REACHAVOID_{name.upper()}`" in readme, name



class _Body(BaseModel):
    x: int


async def _seven(request: Request) -> int:
    return 7 if request.app.state.offload is not None else 0


_ROUTER = APIRouter(route_class=JSONBodyRoute)


@_ROUTER.post("/direct")
async def _direct(body: _Body, dep: Annotated[int, Depends(_seven)], request: Request) -> Response:
    return JSONResponse({"x": body.x, "dep": dep, "path": request.url.path})


@_ROUTER.post("/header")
async def _header(body: _Body, x_tag: Annotated[str, Header()]) -> Response:
    return JSONResponse({"x": body.x, "tag": x_tag})


@_ROUTER.post("/plain")
async def _plain(body: _Body) -> dict[str, int]:
    return {"x": body.x}


def test_json_body_routes_call_plain_endpoints_directly_and_others_through_fastapi() -> None:
    """An endpoint taking its body, the request and request-only dependencies is called directly
    (service.offload._direct_call); one that also takes a header, or returns a plain value for FastAPI
    to serialize, goes through FastAPI's handler.  Each answers what its own signature asks for."""
    app = FastAPI()
    app.include_router(_ROUTER)
    app.state.offload = Offload(1)
    routes = {r.path: r for r in _ROUTER.routes if isinstance(r, JSONBodyRoute)}
    assert _direct_call(routes["/direct"].dependant, routes["/direct"].body_field) is not None
    assert _direct_call(routes["/header"].dependant, routes["/header"].body_field) is None
    assert _direct_call(routes["/plain"].dependant, routes["/plain"].body_field) is None
    with TestClient(app) as c:
        assert c.post("/direct", json={"x": 3}).json() == {"x": 3, "dep": 7, "path": "/direct"}
        assert c.post("/header", json={"x": 4}, headers={"x-tag": "t"}).json() == {"x": 4, "tag": "t"}
        assert c.post("/header", json={"x": 4}).status_code == 422
        assert c.post("/plain", json={"x": 5}).json() == {"x": 5}
        assert c.post("/direct", json={"x": "no"}).status_code == 422
        app.dependency_overrides[_seven] = lambda: 8            # overrides still apply (through FastAPI)
        assert c.post("/direct", json={"x": 3}).json()["dep"] == 8
