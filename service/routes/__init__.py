"""The routes, one module per resource (``docs``: Swagger UI with its assets served locally)."""

from . import docs, health, jobs, reach_sets, systems, underapprox

__all__ = ["docs", "health", "jobs", "reach_sets", "systems", "underapprox"]
