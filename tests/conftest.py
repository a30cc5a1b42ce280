"""Test-session setup: one BLAS thread, as in the service's worker processes (2-core machines), and the
compiled kernels loaded (or, in a fresh checkout, compiled) before the first test, as a worker does at
start (:func:`worker.tasks.initialize`), so that no test's time limit pays for compilation."""

import pytest

from worker.execution.threads import limit_blas_threads

_LIMITS = limit_blas_threads()


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    from worker.tasks import initialize
    initialize()
