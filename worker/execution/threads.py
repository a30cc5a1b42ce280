"""One BLAS thread per process, for every BLAS the numerics load.

threadpoolctl only limits libraries already loaded, and scipy ships its own
OpenBLAS (loaded lazily by scipy.optimize and friends) beside numpy's.  An
unlimited second BLAS spins threads inside every L-BFGS-B step (measured:
~1 ms per step instead of ~40 us on 2 cores), so load them all first.
"""

from __future__ import annotations

from typing import Any

__all__ = ["limit_blas_threads"]


def limit_blas_threads() -> Any:
    """Limit every BLAS/OpenMP pool to one thread; keep the returned object alive."""
    import scipy.linalg  # noqa: F401  (each import below loads a BLAS-linked extension)
    import scipy.optimize  # noqa: F401
    import scipy.special  # noqa: F401
    import scipy.stats  # noqa: F401
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)
