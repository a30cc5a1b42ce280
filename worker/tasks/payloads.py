"""Everything that crosses to a worker process and back, typed: task payloads in, task results out.

Plain frozen dataclasses of JSON-like data (lists, numbers, strings, ``None`` for an unbounded
side of a box), so they pickle cheaply to any backend and import nothing heavy: the service
builds the payloads, :mod:`worker.tasks` runs them.  A result's kind is its type.

``problem`` is the request's problem as plain data, shaped like the HTTP body::

    {"system": {"A", "B", "F"?, "disturbance": {"type": ..., <its fields>}}, "horizon", "input_set",
     "safe_set" + "target_set" | "tube"}

``options`` holds :class:`worker.engine.model.options.Options` fields (``memory_mb`` set by the service).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..engine.methods.registry import DEFAULT
from ..engine.model.options import Options

__all__ = ["PROBLEM_FIELDS", "Anchored", "Answer", "Finish", "Query", "Rays", "RaysDone", "Reach", "ReachAnswer",
           "Task", "Trajectories", "TrajectoriesAnswer", "WorkerInfo"]

Plain = dict[str, Any]

PROBLEM_FIELDS = ("system", "horizon", "input_set", "safe_set", "target_set", "tube")
"""The request fields that make up ``problem``."""


@dataclass(frozen=True)
class Query:
    """One query (or a contiguous part of a batch): solve ``problem`` from ``x0`` with ``method``."""

    problem: Plain
    x0: Any                              # a state (n numbers), a belief {"mean", "cov"}, or a list of either
    method: str
    options: Plain
    input_sequence: list[list[float]] | None = None
    input_sequences: list[list[list[float]]] | None = None   # candidate plans for one x0
    policy: Plain | None = None          # a closed-loop policy to certify ({"offsets", "feedback"} or tracking)
    seconds: float = 0.0                 # how long it may run (the method's estimate: it stops itself then)
    cost_s: float = 0.0                  # how long it is predicted to run (its lane: docs/operations.md)
    deadline_at: float | None = None     # a part of a split batch: the batch's time.time() deadline

    @classmethod
    def from_body(cls, body: Mapping[str, Any], **options: Any) -> Query:
        """A ``POST /v1/underapprox`` body (plain data) as a payload, ``options`` added to its own; it may
        run as long as its time limit."""
        opts = {**(body.get("options") or {}), **options}
        return cls({k: body.get(k) for k in PROBLEM_FIELDS}, body["x0"], body.get("method", DEFAULT), opts,
                   body.get("input_sequence"), body.get("input_sequences"), body.get("policy"),
                   float(opts.get("time_limit_s", Options.time_limit_s)))

    @property
    def many(self) -> bool:
        """Whether ``x0`` is a list of initial states (a batch), not one."""
        return isinstance(self.x0, list) and bool(self.x0) and isinstance(self.x0[0], list | dict)


@dataclass(frozen=True)
class Reach:
    """A stochastic reach set: the states of ``slice`` whose plans succeed with probability >= ``threshold``."""

    problem: Plain
    threshold: float
    method: str
    options: Plain
    directions: int | list[list[float]] = 20
    slice: Plain | None = None           # {"E", "f"}, or None for all of R^n
    seconds: float = 0.0
    cost_s: float = 0.0                  # how long it is predicted to run (its lane)


@dataclass(frozen=True)
class Rays:
    """The vertices of some rays of a reach set (indices into ``directions``), within ``seconds``."""

    reach: Reach
    anchor: Plain
    directions: list[list[float]]
    rays: list[int]
    seconds: float
    deadline_at: float | None = None     # the reach set's time.time() deadline (a part may start late)


@dataclass(frozen=True)
class Finish:
    """A reach set's hull from the vertices found (``timed_out``: some rays gave none in time)."""

    reach: Reach
    anchor: Plain
    directions: list[list[float]]
    vertices: list[Plain]
    timed_out: bool
    timing: dict[str, float]
    seconds: float


@dataclass(frozen=True)
class Trajectories:
    """Sampled runs of a plan (``input_sequence``) or a policy (``{"offsets", "feedback"}``) from ``x0``."""

    problem: Plain
    x0: list[float]
    samples: int
    coordinates: list[int]
    options: Plain
    input_sequence: list[list[float]] | None = None
    policy: Plain | None = None
    seed: int = 0
    seconds: float = 0.0


Task = Query | Reach | Rays | Finish | Trajectories
"""Every payload a worker runs; ``seconds`` is how long each may take (the timeout adds the service's grace)."""


@dataclass(frozen=True)
class WorkerInfo:
    """Where and when a task ran (``started_at`` is ``time.time()``; ``parts``: tasks merged into it)."""

    pid: int
    started_at: float
    parts: int = 1


@dataclass(frozen=True)
class Answer:
    """A query's response body as the HTTP API returns it (JSON-ready), where it was computed, and whether
    the per-problem work (precomputation, DP solve) came from the worker's cache."""

    body: Plain
    worker: WorkerInfo
    cache_hit: bool


@dataclass(frozen=True)
class ReachAnswer:
    """A reach set's response body (JSON-ready) and where its first step ran (a reach set has no cache lookup)."""

    body: Plain
    worker: WorkerInfo


@dataclass(frozen=True)
class TrajectoriesAnswer:
    """Sampled trajectories' response body (JSON-ready) and where they were simulated."""

    body: Plain
    worker: WorkerInfo


@dataclass(frozen=True)
class Anchored:
    """A reach set's first step when something reaches the threshold: the anchor and the directions."""

    anchor: Plain
    directions: list[list[float]]
    timing: dict[str, float]
    worker: WorkerInfo


@dataclass(frozen=True)
class RaysDone:
    """The vertices of :class:`Rays` (None where a ray gave none) and the CPU seconds they took."""

    vertices: list[Plain | None]
    cpu_s: float
