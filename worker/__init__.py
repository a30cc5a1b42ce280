"""Numerics for the reach-avoid service: no web framework is imported here.

The front door is :func:`solve`; everything else is the problem model.
"""

from .problem import Gaussian, Options, Problem, QueryResult, SolveResult, System, Timing
from .sets import Box, Polytope
from .solve import METHODS, solve

__all__ = ["Box", "Gaussian", "METHODS", "Options", "Polytope", "Problem", "QueryResult",
           "SolveResult", "System", "Timing", "solve"]
