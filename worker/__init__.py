"""Numerics for the reach-avoid service: no web framework is imported here.

The front door is :func:`solve`; everything else is the problem model.
"""

from .engine.disturbances import GaussianMixture, Laplace, Samples, StudentT, Uniform
from .engine.problem import Disturbance, Gaussian, Options, Problem, QueryResult, SolveResult, System, Timing
from .engine.sets import Box, Polytope
from .engine.solve import METHODS, solve

__all__ = ["Box", "Disturbance", "Gaussian", "GaussianMixture", "Laplace", "METHODS", "Options", "Polytope",
           "Problem", "QueryResult", "Samples", "SolveResult", "StudentT", "System", "Timing", "Uniform", "solve"]
