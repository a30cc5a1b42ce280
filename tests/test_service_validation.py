"""Request validation: every class of invalid request is a 422 (or 413) naming the field at fault.

In-process (the app with an inline executor): validation happens before any work is queued.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service import models
from service.app import create_app
from service.settings import Settings
from service.testing.servers import DI, InlineExecutor, di_request, with_value
from worker.engine.methods import REGISTRY


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(data_dir=tmp_path_factory.mktemp("validation"), max_body_bytes=64 * 1024,
                        max_batch=16, max_horizon=200)
    with TestClient(create_app(settings, executor=InlineExecutor())) as c:
        yield c


def _with(change: Callable[[dict], Any]) -> dict:
    body = di_request("chance")
    change(body)
    return body


def _set(path: str, value: Any) -> Callable[[dict], None]:
    def change(body: dict) -> None:
        keys = path.split(".")
        node = body
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        last = keys[-1]
        if last.isdigit():
            node[int(last)] = value
        else:
            node[last] = value
    return change


def _fields(response: Any) -> list[str]:
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["code"] == "validation_error"
    assert body["request_id"] == response.headers["x-request-id"]
    assert "Traceback" not in response.text
    for item in body["detail"]:
        assert item["msg"].startswith(item["field"] + ":"), item   # every message names its field
        assert item["loc"][0] == "body"
    return [item["field"] for item in body["detail"]]


CASES: list[tuple[str, Callable[[dict], Any], str, str]] = [
    # (name, change, the field named, a word in its message)
    ("B rows", _set("system.B", [[0.005], [0.1], [0.0]]), "system.B", "2 rows"),
    ("A not square", _set("system.A", [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0]]), "system.A", "square"),
    ("A ragged", _set("system.A", [[1.0, 0.1], [0.0]]), "system.A[1]", "entries"),
    ("LTV length", _set("system.A", [[[1.0, 0.1], [0.0, 1.0]]] * 3), "system.A", "10 matrices"),
    ("LTV member shape", _set("system.B", [[[0.005], [0.1]]] * 9 + [[[0.005, 0.0], [0.1, 0.0]]]),
     "system.B[9]", "like the first"),
    ("F vs mean", _set("system.F", [[1.0], [0.0]]), "system.disturbance.mean", "1 entries"),
    ("cov shape", _set("system.disturbance.cov", [[0.01, 0.0]]), "system.disturbance.cov", "2 x 2"),
    ("cov not PSD", _set("system.disturbance.cov", [[0.01, 0.0], [0.0, -0.01]]), "system.disturbance.cov",
     "positive semidefinite"),
    ("cov not symmetric", _set("system.disturbance.cov", [[0.01, 0.005], [0.0, 0.01]]),
     "system.disturbance.cov", "symmetric"),
    ("bool as number", _set("system.A.0.0", True), "system.A[0][0]", "valid number"),
    ("string as number", _set("system.B.0.0", "0.005"), "system.B[0][0]", "valid number"),
    ("bool as integer", _set("horizon", True), "horizon", "integer"),
    ("fractional integer", _set("horizon", 10.5), "horizon", "integer"),
    ("empty box", _set("target_set", {"lower": [0.5, 0.0], "upper": [0.4, 1.0]}), "target_set", "empty"),
    ("empty polytope", _set("safe_set", {"H": [[1.0, 0.0], [-1.0, 0.0]], "g": [0.0, -1.0]}), "safe_set", "empty"),
    ("box length", _set("safe_set", {"lower": [-1.0], "upper": [1.0]}), "safe_set.lower", "2 bounds"),
    ("polytope columns", _set("safe_set", {"H": [[1.0]], "g": [1.0]}), "safe_set.H[0]", "2 columns"),
    ("polytope g", _set("safe_set", {"H": [[1.0, 0.0]], "g": [1.0, 2.0]}), "safe_set.g", "rows of H"),
    ("input set dim", _set("input_set", {"lower": [-1.0, -1.0], "upper": [1.0, 1.0]}), "input_set.lower",
     "m = 1"),
    ("x0 size", _set("x0", [0.1, 0.9, 0.0]), "x0", "2 entries"),
    ("x0 batch member", _set("x0", [[0.1, 0.9], [0.1]]), "x0[1]", "2 entries"),
    ("batch limit", _set("x0", [[0.1, 0.9]] * 17), "x0", "max_batch"),
    ("horizon limit", _set("horizon", 10**6), "horizon", "max_horizon"),
    ("tube length", lambda b: (b.pop("safe_set"), b.pop("target_set"), b.update(tube=[DI["safe_set"]] * 3)),
     "tube", "10 sets"),
    ("tube and safe set", lambda b: b.update(tube=[DI["safe_set"]] * 10), "tube", "not both"),
    ("missing target", lambda b: b.pop("target_set"), "target_set", "required"),
    ("input_sequence rows", _set("input_sequence", [[0.0]] * 9), "input_sequence", "10 rows"),
    ("input_sequence outside U", _set("input_sequence", [[0.0]] * 9 + [[2.0]]), "input_sequence", "input set"),
    ("input_sequence with dp", lambda b: b.update(method="dp", input_sequence=[[0.0]] * 10), "input_sequence",
     "dp"),
    ("absurd DP grid", lambda b: b.update(method="dp", options={"grid_spacing": 1e-4}), "options.grid_spacing",
     "max_dp_cells"),
    ("DP grid list length", lambda b: b.update(method="dp", options={"grid_spacing": [0.1]}),
     "options.grid_spacing", "list of 2"),
    ("unbounded set for DP", lambda b: b.update(method="dp", target_set={"lower": [None, -0.5],
                                                                         "upper": [0.5, 0.5]}),
     "target_set", "bounded"),
    ("confidence range", _set("options", {"confidence": 0.3}), "options.confidence", "greater than"),
    ("tolerance below 1e-5", _set("options", {"tolerance": 1e-6}), "options.tolerance", "greater than or equal"),
    ("time limit", _set("options", {"time_limit_s": 10_000.0}), "options.time_limit_s", "max_time_limit_s"),
    ("negative spacing", _set("options", {"grid_spacing": -0.1}), "options.grid_spacing", "greater than 0"),
    ("bool option as bool only", _set("options", {"return_value_function": 1}), "options.return_value_function",
     "boolean"),
    ("unknown option", _set("options", {"confidance": 0.9}), "options.confidance", "Extra"),
    ("unknown method", _set("method", "magic"), "method", "ftbu"),
    ("unknown disturbance", _set("system.disturbance.type", "cauchy"), "system.disturbance", "gaussian"),
    ("set neither box nor polytope", _set("safe_set", 3), "safe_set", "dictionary"),
    ("student_t scale shape", _set("system.disturbance", {"type": "student_t", "mean": [0.0, 0.0],
                                                          "scale": [[0.01]], "dof": 5}),
     "system.disturbance.scale", "2 x 2"),
    ("student_t dof", _set("system.disturbance", {"type": "student_t", "mean": [0.0, 0.0],
                                                  "scale": [[0.01, 0.0], [0.0, 0.01]], "dof": -1}),
     "system.disturbance.dof", "greater than 0"),
    ("laplace scale sign", lambda b: b.update(method="ftbu", system={**b["system"], "disturbance": {
        "type": "laplace", "mean": [0.0, 0.0], "scale": [0.07, -0.07]}}), "system.disturbance.scale", "positive"),
    ("mixture lengths", _set("system.disturbance", {"type": "gaussian_mixture", "weights": [0.5, 0.5],
                                                    "means": [[0.0, 0.0]], "covs": [[[0.01, 0.0], [0.0, 0.01]]]}),
     "system.disturbance.weights", "one entry per weight"),
    ("too few samples", lambda b: b.update(method="ftbu", system={**b["system"], "disturbance": {
        "type": "samples", "samples": [[0.0, 0.0]] * 10}}), "system.disturbance.samples", "at least"),
    ("samples row size", _set("system.disturbance", {"type": "samples", "samples": [[0.0, 0.0, 0.0]] * 300}),
     "system.disturbance.samples[0]", "2 entries"),
    ("chance needs a Gaussian", _set("system.disturbance", {"type": "uniform", "lower": [-0.1, -0.1],
                                                            "upper": [0.1, 0.1]}), "method", "Gaussian"),
    # beliefs about x0 and candidate plans (issue 22)
    ("belief cov not PSD", _set("x0", {"mean": [0.1, 0.9], "cov": [[0.01, 0.0], [0.0, -0.01]]}), "x0.cov",
     "positive semidefinite"),
    ("belief cov not symmetric", _set("x0", {"mean": [0.1, 0.9], "cov": [[0.01, 0.005], [0.0, 0.01]]}), "x0.cov",
     "symmetric"),
    ("belief cov shape", _set("x0", {"mean": [0.1, 0.9], "cov": [[0.01]]}), "x0.cov", "expected 2 rows"),
    ("belief mean size", _set("x0", {"mean": [0.1], "cov": [[0.01, 0.0], [0.0, 0.01]]}), "x0.mean", "2 entries"),
    ("belief cov entry", _set("x0", {"mean": [0.1, 0.9], "cov": [[0.01, "x"], [0.0, 0.01]]}), "x0.cov[0][1]",
     "valid number"),
    ("belief in a list", _set("x0", [{"mean": [0.1, 0.9], "cov": [[0.01, 0.0], [0.0, 0.01]]},
                                     {"mean": [0.1, 0.9], "cov": [[-0.01, 0.0], [0.0, 0.01]]}]), "x0[1].cov",
     "positive semidefinite"),
    ("points and beliefs mixed", _set("x0", [[0.1, 0.9], {"mean": [0.1, 0.9], "cov": [[0.01, 0.0], [0.0, 0.01]]}]),
     "x0", "not a mix"),
    ("belief with dp", lambda b: b.update(method="dp", x0={"mean": [0.1, 0.9], "cov": [[0.01, 0.0], [0.0, 0.01]]}),
     "x0", "point initial states"),
    ("belief cov with affine", lambda b: b.update(method="affine", x0={"mean": [0.1, 0.9],
                                                                       "cov": [[0.01, 0.0], [0.0, -0.01]]}),
     "x0.cov", "positive semidefinite"),
    ("policy x0_feedback rows", lambda b: b.update(method="affine", policy={
        "offsets": [[0.0]] * 10, "feedback": [[0.0] * 20] * 10, "x0_feedback": [[0.0, 0.0]] * 9}),
     "policy.x0_feedback", "10 rows"),
    ("policy x0_feedback entries", lambda b: b.update(method="affine", policy={
        "offsets": [[0.0]] * 10, "feedback": [[0.0] * 20] * 10, "x0_feedback": [[0.0]] * 10}),
     "policy.x0_feedback[0]", "2 entries"),
    ("candidate rows", _set("input_sequences", [[[0.0]] * 10, [[0.0]] * 9]), "input_sequences[1]", "10 rows"),
    ("candidate inputs", _set("input_sequences", [[[0.0]] * 9 + [[0.0, 1.0]]]), "input_sequences[0][9]", "1 inputs"),
    ("candidate outside U", _set("input_sequences", [[[0.0]] * 10, [[0.0]] * 9 + [[2.0]]]), "input_sequences[1]",
     "input set"),
    ("candidates for a batch", lambda b: b.update(x0=[[0.1, 0.9]] * 2, input_sequences=[[[0.0]] * 10]), "x0",
     "one initial state"),
    ("candidates limit", _set("input_sequences", [[[0.0]] * 10] * 17), "input_sequences", "max_batch"),
    ("candidates and a plan", lambda b: b.update(input_sequence=[[0.0]] * 10, input_sequences=[[[0.0]] * 10]),
     "input_sequences", "not both"),
    ("candidates with dp", lambda b: b.update(method="dp", input_sequences=[[[0.0]] * 10]), "input_sequences",
     "dp"),
    ("simultaneous is ftbu's", _set("options", {"simultaneous": False}), "options.simultaneous", "does not apply"),
]


@pytest.mark.parametrize("name,change,field,word", CASES, ids=[c[0] for c in CASES])
def test_invalid_request_names_the_field(client: TestClient, name: str, change: Callable, field: str,
                                         word: str) -> None:
    response = client.post("/v1/underapprox", json=_with(change))
    fields = _fields(response)
    assert field in fields, (fields, response.json())
    msg = next(i["msg"] for i in response.json()["detail"] if i["field"] == field)
    assert word.lower() in msg.lower(), msg


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_refused(client: TestClient, literal: str) -> None:
    text = json.dumps(with_value(di_request("chance"), ("system", "B", 0, 0), "@")).replace('"@"', literal, 1)
    response = client.post("/v1/underapprox", content=text, headers={"content-type": "application/json"})
    assert _fields(response) == ["system.B[0][0]"]
    assert "finite" in response.json()["detail"][0]["msg"]


def test_all_problems_are_reported_at_once(client: TestClient) -> None:
    body = _with(lambda b: (b.update(x0=[1.0]), b["options"].update(confidence=2.0) if "options" in b
                            else b.update(options={"confidence": 2.0, "seed": -1})))
    fields = _fields(client.post("/v1/underapprox", json=body))
    assert {"options.confidence", "options.seed"} <= set(fields)


def test_the_jobs_endpoint_validates_the_same_way(client: TestClient) -> None:
    response = client.post("/v1/jobs", json=_with(_set("system.B", [[0.005]])))
    assert "system.B" in _fields(response)


def test_invalid_json_is_a_422(client: TestClient) -> None:
    response = client.post("/v1/underapprox", content=b'{"system": ', headers={"content-type": "application/json"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "json_invalid"


def test_oversized_body_is_a_413(client: TestClient) -> None:
    body = di_request("chance")
    body["x0"] = [[0.1, 0.9]] * 8000   # ~100 KB, over the 64 KiB limit of this app
    response = client.post("/v1/underapprox", json=body)
    assert response.status_code == 413, response.text
    assert response.json()["code"] == "payload_too_large"
    assert response.headers["x-request-id"]


def test_box_sides_may_be_unbounded(client: TestClient) -> None:
    body = di_request("chance")
    body["safe_set"] = {"lower": [-1.0, None], "upper": [1.0, None]}
    response = client.post("/v1/underapprox", json=body)
    assert response.status_code == 200, response.text
    assert 0.0 < response.json()["results"][0]["lower_bound"] <= 1.0


@pytest.mark.slow
def test_a_valid_request_reaches_the_executor_as_plain_data(tmp_path: Path) -> None:
    ex = InlineExecutor()
    with TestClient(create_app(Settings(data_dir=tmp_path, timeout_grace_s=7.0), executor=ex)) as c:
        body = copy.deepcopy(DI)
        body["options"] = {"time_limit_s": 3.0}
        assert c.post("/v1/underapprox", json=body).status_code == 200
    payload, timeout = ex.submitted[0]
    assert timeout == pytest.approx(10.0)          # time limit + grace: the hard per-task timeout
    assert payload.problem["system"]["A"] == [[1.0, 0.1], [0.0, 1.0]]
    plain = dataclasses.asdict(payload)
    assert json.loads(json.dumps(plain)) == plain   # plain JSON-able data only


_DRAWS = np.round(0.1 * np.random.default_rng(7).standard_normal((2000, 2)), 4).tolist()   # 150 held out


@pytest.mark.slow
@pytest.mark.parametrize("disturbance,source", [
    ({"type": "laplace", "mean": [0.0, 0.0], "scale": [0.07, 0.07]}, "clopper_pearson"),
    ({"type": "student_t", "mean": [0.0, 0.0], "scale": [[0.006, 0.0], [0.0, 0.006]], "dof": 5}, "clopper_pearson"),
    ({"type": "uniform", "lower": [-0.17, -0.17], "upper": [0.17, 0.17]}, "clopper_pearson"),
    ({"type": "gaussian_mixture", "weights": [0.5, 0.5], "means": [[0.05, 0.05], [-0.05, -0.05]],
      "covs": [[[0.0075, -0.0025], [-0.0025, 0.0075]]] * 2}, "clopper_pearson"),
    ({"type": "samples", "samples": _DRAWS}, "clopper_pearson_holdout"),
])
def test_non_gaussian_disturbances_are_served(client: TestClient, disturbance: dict, source: str) -> None:
    """Every disturbance type of the API, at about the reference covariance 0.01 I (W* ~ 0.43)."""
    body = di_request("ftbu", tolerance=0.02)
    body["system"]["disturbance"] = disturbance
    response = client.post("/v1/underapprox", json=body)
    assert response.status_code == 200, response.text
    (res,) = response.json()["results"]
    assert res["bound_source"] == source and res["chance_bound"] is None
    assert 0.25 < res["lower_bound"] < 0.5
    body["method"] = "dp"
    body["options"] = {"grid_spacing": 0.05, "input_spacing": 0.25}
    response = client.post("/v1/underapprox", json=body)
    assert response.status_code == 200, response.text
    (dp,) = response.json()["results"]
    assert dp["value"] >= res["lower_bound"] - 0.02          # FTBU <= DP, up to the coarse grid


@pytest.mark.parametrize(("method", "options", "field"), [
    ("ftbu", {"grid_spacing": 0.1}, "options.grid_spacing"),             # DP only
    ("affine", {"return_value_function": True}, "options.return_value_function"),
    ("chance", {"tolerance": 1e-3}, "options.tolerance"),                 # Boole's bound is exact
    ("chance", {"confidence": 0.9}, "options.confidence"),
    ("dp", {"randomizations": 4}, "options.randomizations"),             # DP does not sample
])
def test_an_option_the_method_does_not_read_is_a_422(client: TestClient, method: str, options: dict,
                                                     field: str) -> None:
    response = client.post("/v1/underapprox", json=di_request(method, **options))
    assert _fields(response) == [field]
    assert f"method {method!r}" in response.json()["detail"][0]["msg"]


@pytest.mark.slow
def test_every_option_is_read_by_some_method_and_defaults_are_never_refused(client: TestClient) -> None:
    request_options = set(models.Options.model_fields)
    reads = {name: m.options for name, m in REGISTRY.items()}
    assert set().union(*reads.values()) == request_options     # the methods name real options, all of them
    for method, names in reads.items():
        assert "time_limit_s" in names
        explicit = {k: v for k, v in models.Options().model_dump().items() if k in names}   # defaults, spelled out
        response = client.post("/v1/underapprox", json=di_request(method, **explicit))
        assert response.status_code == 200, response.text


@pytest.mark.slow
def test_a_reach_set_refuses_dp_options_and_keeps_confidence_for_chance(client: TestClient) -> None:
    body = {k: DI[k] for k in ("system", "horizon", "input_set", "safe_set", "target_set")} | {
        "threshold": 0.4, "directions": 4, "method": "chance"}
    response = client.post("/v1/reach_sets", json=body | {"options": {"grid_spacing": 0.1}})
    assert _fields(response) == ["options.grid_spacing"] and "a reach set" in response.json()["detail"][0]["msg"]
    for sampling in ({"tolerance": 1e-3}, {"randomizations": 4}, {"mc_samples": 10}):   # Boole's bound samples nothing
        response = client.post("/v1/reach_sets", json=body | {"options": sampling})
        assert _fields(response) == [f"options.{next(iter(sampling))}"], sampling
    ok = client.post("/v1/reach_sets", json=body | {"options": {"confidence": 0.95, "time_limit_s": 5.0}})
    assert ok.status_code != 422, ok.text
