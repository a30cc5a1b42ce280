"""Schema-driven fuzzing of the service with schemathesis (a test extra), in process (ASGI), against the
committed ``openapi/openapi.json``: every response must match the document and none may be a 5xx.
``tests/test_fuzz.py`` runs a few hundred cases, ``python -m bench.fuzz`` a longer campaign.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import schemathesis
from fastapi import FastAPI
from schemathesis.core.failures import Failure, FailureGroup
from schemathesis.openapi.checks import AllowHeaderMismatch, UndefinedStatusCode
from schemathesis.python.asgi import shutdown_lifespans
from schemathesis.specs.openapi.checks import positive_data_acceptance

from service.app import create_app
from service.settings import Settings

__all__ = ["AUTH", "EXCLUDED_CHECKS", "LIMITS", "SCHEMA_PATH", "fuzz_app", "load_schema", "running", "validate"]

ROOT = Path(__file__).resolve().parents[2]
SCHEMA_PATH = ROOT / "openapi" / "openapi.json"

LIMITS: dict[str, Any] = {
    "workers": 2, "queue_size": 16, "max_dim": 4, "max_horizon": 12, "max_dim_horizon": 40, "max_batch": 3,
    "max_time_limit_s": 1.0, "max_mc_samples": 20_000, "max_dp_cells": 20_000, "max_dp_inputs": 50,
    "timeout_grace_s": 3.0, "shutdown_grace_s": 0.5, "log_level": "error", "token": "fuzz-token",
}
"""Server limits that keep every accepted generated request short (and a token: the document declares one)."""

AUTH = {"Authorization": "Bearer fuzz-token"}

EXCLUDED_CHECKS = [positive_data_acceptance]
"""A schema-valid body may still be a 422: shapes across fields (A is n x n, x0 has n entries), PSD
covariances and registered system ids are checked by the service, not expressible in JSON Schema."""


def known_deviation(failure: Failure) -> bool:
    """Documented gaps left to the service's owners (see the README's Reliability section).

    - a body that is not UTF-8 gets FastAPI's 400 "There was an error parsing the body", not in the document;
    - Starlette's 405 lists in ``Allow`` only the methods of the first route matching the path.
    """
    return ((isinstance(failure, UndefinedStatusCode) and failure.status_code == 400)
            or isinstance(failure, AllowHeaderMismatch))


def validate(case: Any) -> tuple[Any, list[str]]:
    """Send ``case`` and run the checks; the response and the known deviations seen.

    Raises :class:`FailureGroup` with every other failed check.
    """
    try:
        return case.call_and_validate(headers=AUTH, excluded_checks=EXCLUDED_CHECKS), []
    except FailureGroup as group:
        known = [f for f in group.exceptions if known_deviation(f)]
        rest = [f for f in group.exceptions if not known_deviation(f)]
        if rest:
            raise FailureGroup(rest, str(group)) from None
        return None, [f"{case.operation.label}: {f.title}" for f in known]
    except Failure as failure:
        if known_deviation(failure):
            return None, [f"{case.operation.label}: {failure.title}"]
        raise


def fuzz_app(data_dir: Path) -> FastAPI:
    """The service with :data:`LIMITS` and its job store in ``data_dir``."""
    return create_app(Settings(data_dir=data_dir, **LIMITS))


def load_schema(app: FastAPI) -> Any:
    """The committed OpenAPI document, its calls sent to ``app`` in process."""
    schema = schemathesis.openapi.from_path(str(SCHEMA_PATH))
    schema.app = app
    return schema


@contextmanager
def running() -> Iterator[None]:
    """Stop the apps' lifespans (pool and job store) after the block.

    Schemathesis starts an app's lifespan on its first call and keeps it for the process.
    """
    try:
        yield
    finally:
        shutdown_lifespans()
