"""Test-session setup: one BLAS thread, as in the service's worker processes (2-core machines)."""

from threadpoolctl import threadpool_limits

threadpool_limits(1)
