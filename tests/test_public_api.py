"""The public names: what ``worker``, ``worker.execution`` and ``service.client`` export, and the one
list of disturbance types that the engine, the request models and validation share."""

from __future__ import annotations

import importlib
import subprocess
import sys
import typing

import pytest

import worker
import worker.execution
from service import client, models
from worker.engine.model.disturbances import DISTURBANCES

PUBLIC = {
    worker: ["Box", "Disturbance", "Gaussian", "GaussianMixture", "Laplace", "METHODS", "Options", "Polytope",
             "Problem", "QueryResult", "Samples", "SolveResult", "StudentT", "System", "Timing", "Uniform", "solve"],
    worker.execution: ["Executor", "OnProgress", "OnStart", "PoolExecutor", "QueueFull", "Reporter", "Task",
                       "TaskTimeout", "WorkerDied", "ping"],
    client: ["AsyncClient", "BaseClient", "Client", "ComputeError", "InvalidRequestError", "NotFoundError",
             "OverloadedError", "PolicyRunner", "ServiceError", "UnauthorizedError", "blend_plan"],
}


@pytest.mark.parametrize("module", list(PUBLIC), ids=lambda m: m.__name__)
def test_all_is_sorted_complete_and_importable(module: object) -> None:
    names = module.__all__  # type: ignore[attr-defined]
    # sorted, classes and constants before functions; a new public name is added here on purpose
    assert names == sorted(names, key=lambda n: (n[0].islower(), n)) == PUBLIC[module]
    for name in names:
        assert getattr(module, name) is not None
    assert set(names) <= set(dir(module))


def test_worker_names_live_in_the_engine() -> None:
    for name in set(worker.__all__) - {"METHODS"}:
        assert getattr(worker, name).__module__.startswith("worker.engine."), name
    with pytest.raises(AttributeError):
        worker.no_such_name  # noqa: B018
    assert importlib.import_module("worker.tasks.query").solve_query is not None   # a submodule imports as such


@pytest.mark.slow
def test_the_client_does_not_import_the_numerics() -> None:
    code = "import sys, service.client; print(sorted(m for m in ('scipy', 'numba') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_every_disturbance_type_has_a_request_model_with_the_engine_fields() -> None:
    members = typing.get_args(typing.get_args(models.Disturbance)[0])
    by_tag = {typing.get_args(m.model_fields["type"].annotation)[0]: m for m in members}
    assert tuple(by_tag) == models.DISTURBANCE_TYPES == tuple(DISTURBANCES)
    for tag, cls in DISTURBANCES.items():
        assert cls.type == tag and isinstance(cls.FIELDS, dict)
        assert list(by_tag[tag].model_fields) == ["type", *cls.FIELDS], tag
        assert all(callable(getattr(cls, f)) for f in ("sample", "key", "mean_vector", "covariance"))
        assert isinstance(cls.dim, property)
