"""Schemathesis against the committed OpenAPI document, in process: a few hundred generated requests
(valid and invalid) across every operation; no 5xx, every response as documented.  The longer
campaign is ``python -m bench.fuzz``."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, Phase, settings

from service.testing.fuzz import fuzz_app, load_schema, running, validate

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

DATA_DIR = Path(tempfile.mkdtemp(prefix="reachavoid-fuzz-"))
APP = fuzz_app(DATA_DIR)
schema = load_schema(APP)      # at module level: schemathesis' fixture mode breaks on pytest 9


@pytest.fixture(scope="module", autouse=True)
def _serving() -> Iterator[None]:
    with running():
        yield
    shutil.rmtree(DATA_DIR, ignore_errors=True)


@schema.parametrize()
@settings(max_examples=30, deadline=None, database=None, phases=[Phase.explicit, Phase.generate],
          suppress_health_check=list(HealthCheck))
def test_api(case: Any) -> None:
    response, _known = validate(case)
    assert response is None or response.status_code < 500
