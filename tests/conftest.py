"""Test-session setup: one BLAS thread, as in the service's worker processes (2-core machines)."""

from worker.execution.threads import limit_blas_threads

_LIMITS = limit_blas_threads()
