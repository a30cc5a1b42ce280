"""What runs in a worker process: the worker-side adapters between typed payloads and the engine.

:mod:`~worker.tasks.payloads` holds every type that crosses to a worker and back;
:mod:`~worker.tasks.query`, :mod:`~worker.tasks.reach` and :mod:`~worker.tasks.playground` are the
task kinds; each runs inside the one per-task wrapper, :func:`worker.tasks.context.running`.
"""

from __future__ import annotations

import gc
import importlib

import numpy as np

from ..engine.methods import REGISTRY
from ..engine.model.disturbances import Gaussian
from ..engine.model.problem import Options, Problem, System
from ..engine.model.sets import Box
from ..engine.optimizers.box import clock
from ..engine.solve import solve

__all__ = ["ENGINE_MODULES", "initialize"]

ENGINE_MODULES = ("worker.tasks.query", "worker.tasks.reach", "worker.tasks.playground", "worker.engine.solvers.ftbu",
                  "worker.engine.solvers.dp", "worker.engine.solvers.affine")
"""Imported once per worker (or once in the fork server) so the first query pays no import cost."""


def initialize() -> None:
    """Worker initializer: import the engines and load (or, after an install, compile) every method's
    kernels now with one tiny query each, so that a worker is warm before ``/readyz`` says ready
    (measured: a cold first query 2.2 s after an install, 0.2-1.2 s with numba's disk cache)."""
    for name in ENGINE_MODULES:
        importlib.import_module(name)
    square = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    warm = Problem(System([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]], Gaussian(np.zeros(2), 0.01 * np.eye(2))), 2,
                   Box(np.array([-1.0]), np.array([1.0])), (square, square))
    for method in REGISTRY:
        solve(warm, np.zeros(2), method, Options(seed=0))
    clock()     # the compiled ascent's clock: its object-mode block cost a worker's first real query 60 ms
    gc.collect()
    gc.freeze()     # the engines' heap (150,000 objects, 75 ms a full collection) out of every later collection
