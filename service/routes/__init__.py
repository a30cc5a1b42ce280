"""The routes, one module per resource."""

from . import health, jobs, reach_sets, systems, underapprox

__all__ = ["health", "jobs", "reach_sets", "systems", "underapprox"]
