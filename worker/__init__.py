"""Numerics for the reach-avoid service: no web framework is imported here.

The front door is :func:`solve`; everything else is the problem model.  The
names are loaded on first use (PEP 562), so importing a light submodule such as
``worker.engine.model.options`` does not pull in scipy and the estimators.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .engine.model.disturbances import Disturbance, Gaussian, GaussianMixture, Laplace, Samples, StudentT, Uniform
    from .engine.model.problem import Options, Problem, QueryResult, SolveResult, System, Timing
    from .engine.model.sets import Box, Polytope
    from .engine.solve import METHODS, solve

__all__ = ["Box", "Disturbance", "Gaussian", "GaussianMixture", "Laplace", "METHODS", "Options", "Polytope",
           "Problem", "QueryResult", "Samples", "SolveResult", "StudentT", "System", "Timing", "Uniform", "solve"]

_HOME = {
    **dict.fromkeys(["Disturbance", "Gaussian", "GaussianMixture", "Laplace", "Samples", "StudentT", "Uniform"],
                    "model.disturbances"),
    **dict.fromkeys(["Options", "Problem", "QueryResult", "SolveResult", "System", "Timing"], "model.problem"),
    **dict.fromkeys(["Box", "Polytope"], "model.sets"),
    **dict.fromkeys(["METHODS", "solve"], "solve"),
}


def __getattr__(name: str) -> Any:
    if name not in _HOME:
        raise AttributeError(f"module 'worker' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"worker.engine.{_HOME[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
