"""The routes, one module per resource (``docs``: Swagger UI, ``playground``: the browser page, each with its
assets served locally)."""

from . import docs, health, jobs, playground, reach_sets, systems, trajectories, underapprox

__all__ = ["docs", "health", "jobs", "playground", "reach_sets", "systems", "trajectories", "underapprox"]
