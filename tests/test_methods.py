"""The method registry: every method is one registered object, and what is derived from it agrees with it.

The engine checks its own options (``worker.solve`` raises :class:`InvalidProblem` naming the
option), and the request models are built from the same declarations.
"""

from __future__ import annotations

import importlib
import pkgutil
import typing
from dataclasses import fields

import numpy as np
import pytest

import worker
import worker.engine.methods as methods
from service import models
from worker.engine.methods import REGISTRY
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.options import CONSTRAINTS, SERVER_OPTIONS, Interval, Options
from worker.engine.model.reference import X1, double_integrator


def test_every_module_of_the_package_registers_one_method_under_its_own_name() -> None:
    found = [info.name for info in pkgutil.iter_modules(methods.__path__) if info.name != "registry"]
    assert sorted(found) == sorted(REGISTRY)
    for name in found:
        module = importlib.import_module(f"worker.engine.methods.{name}")
        assert module.METHOD is REGISTRY[name] and module.METHOD.name == name
    assert worker.METHODS == tuple(REGISTRY) and worker.METHODS[0] == methods.DEFAULT


def test_the_request_models_list_the_registered_methods() -> None:
    assert typing.get_args(models.UnderapproxRequest.model_fields["method"].annotation) == tuple(REGISTRY)
    reach = tuple(name for name, m in REGISTRY.items() if m.reach_options is not None)
    assert typing.get_args(models.ReachSetRequest.model_fields["method"].annotation) == reach


def test_the_request_options_are_the_engine_options_with_the_engine_bounds() -> None:
    schema = models.Options.model_json_schema()["properties"]
    names = [f.name for f in fields(Options) if f.name not in SERVER_OPTIONS]
    assert list(models.Options.model_fields) == names
    default = Options()
    for name in names:
        assert schema[name]["default"] == getattr(default, name), name
        c = CONSTRAINTS[name]
        if isinstance(c, Interval):
            keys = {"ge": "minimum", "gt": "exclusiveMinimum", "le": "maximum", "lt": "exclusiveMaximum"}
            assert {keys[k]: v for k, v in c.bounds().items()} == {
                k: schema[name][k] for k in keys.values() if k in schema[name]}, name
        assert c.description in schema[name]["description"]


@pytest.mark.parametrize(("options", "field"), [
    (Options(randomizations=1), "options.randomizations"),
    (Options(confidence=1.5), "options.confidence"),
    (Options(tolerance=0.0), "options.tolerance"),
    (Options(time_limit_s=float("nan")), "options.time_limit_s"),
    (Options(min_points=128, max_points=64), "options.min_points"),
    (Options(seed=1.5), "options.seed"),  # type: ignore[arg-type]
])
def test_the_engine_refuses_options_out_of_bounds(options: Options, field: str) -> None:
    with pytest.raises(InvalidProblem) as info:
        worker.solve(double_integrator(), X1, options=options)
    assert info.value.loc == field


@pytest.mark.parametrize(("method", "options", "field"), [
    ("chance", Options(tolerance=1e-2), "options.tolerance"),
    ("dp", Options(randomizations=4), "options.randomizations"),
    ("ftbu", Options(grid_spacing=0.1), "options.grid_spacing"),
])
def test_the_engine_refuses_an_option_the_method_does_not_read(method: str, options: Options, field: str) -> None:
    with pytest.raises(InvalidProblem, match="does not apply") as info:
        worker.solve(double_integrator(), X1, method, options)
    assert info.value.loc == field


def test_the_front_door_checks_the_initial_states_and_a_given_plan() -> None:
    p = double_integrator()
    with pytest.raises(InvalidProblem) as info:
        worker.solve(p, np.zeros(3))
    assert info.value.loc == "x0"
    with pytest.raises(InvalidProblem, match="computes a policy") as info:
        worker.solve(p, X1, "dp", input_sequence=np.zeros((p.horizon, p.m)))
    assert info.value.loc == "input_sequence"
    with pytest.raises(InvalidProblem, match="unknown|must be one of"):
        worker.solve(p, X1, "nope")


def test_a_method_declares_only_real_options_and_a_time_estimate() -> None:
    names = {f.name for f in fields(Options)}
    p = double_integrator()
    for m in REGISTRY.values():
        assert m.options <= names and "time_limit_s" in m.options
        assert m.reach_options is None or m.reach_options <= names
        assert m.seconds(p, Options(), 1) == Options().time_limit_s
        assert 0.0 < m.cost(p, Options(), 1) <= Options().time_limit_s       # the lanes' time model
        assert all(nd.bytes >= 0 for nd in m.memory(p, Options(), 2))
        assert sum(nd.bytes for nd in m.result_size(p, Options(), 2)) > 0


def test_affine_sizes_count_a_belief() -> None:
    """A belief x0 adds to the affine estimates: its covariance and the policy's x0 feedback (N m x n numbers)
    in the response, x0's draws and rows in working memory."""
    from worker.engine.support.sizes import JSON_NUMBER_BYTES
    p = double_integrator()
    m = REGISTRY["affine"]
    point, belief = (sum(nd.bytes for nd in m.result_size(p, Options(), 3, b)) for b in (False, True))
    assert belief - point >= 3 * JSON_NUMBER_BYTES * (p.horizon * p.m * p.n + p.n * p.n)
    assert sum(nd.bytes for nd in m.memory(p, Options(), 3, True)) > sum(nd.bytes for nd in m.memory(p, Options(), 3))
