"""The routes, one module per resource."""

from . import health, jobs, systems, underapprox

__all__ = ["health", "jobs", "systems", "underapprox"]
