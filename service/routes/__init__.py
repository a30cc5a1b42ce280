"""The routes, one module per resource (``docs``: Swagger UI with its assets served locally)."""

from . import docs, health, jobs, systems, underapprox

__all__ = ["docs", "health", "jobs", "systems", "underapprox"]
