"""What runs in a worker process: a plain payload in, a plain (JSON-ready) result out.

The payload is a validated request as plain data (nested lists and numbers,
``None`` for an unbounded side of a box), shaped like the HTTP request body::

    {"system": {"A", "B", "F"?, "disturbance": {"type": "gaussian", "mean", "cov"} (or another type)},
     "horizon", "input_set", "safe_set" + "target_set" | "tube",
     "x0" (a point, a {"mean", "cov"} belief, or a list of either kind),
     "input_sequence"? | "input_sequences"? | "policy"?, "method",
     "options": {<worker.engine.model.problem.Options fields>}}

:func:`build` turns it into the worker's dataclasses (their constructors raise
:class:`~worker.engine.model.errors.InvalidProblem` naming the field); :func:`run` solves it through the front door
and returns a plain dict with no NaN or infinity anywhere.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .engine.methods import DEFAULT, REGISTRY, get
from .engine.model.belief import Belief, InitialState, initial_states
from .engine.model.disturbances import disturbance_from_spec
from .engine.model.errors import InvalidProblem
from .engine.model.problem import Options, Problem, System
from .engine.model.sets import Box, ConvexSet, Polytope
from .engine.solve import solve
from .engine.solvers.affine import Given, given_policy
from .engine.support.cache import CACHE

__all__ = ["ENGINE_MODULES", "Query", "build", "build_problem", "build_set", "initialize", "plain", "run"]

ENGINE_MODULES = ("worker.entry", "worker.engine.solvers.ftbu", "worker.engine.solvers.dp",
                  "worker.engine.solvers.affine", "worker.reach_tasks", "worker.playground_tasks")
"""Imported once per worker (or once in the fork server) so the first query pays no import cost."""


@dataclass(frozen=True, eq=False)
class Query:
    """A payload turned into the front door's arguments."""

    problem: Problem
    x0: list[InitialState]
    method: str
    options: Options
    input_sequence: np.ndarray | None
    input_sequences: np.ndarray | None = None
    policy: Given | None = None      # method affine: certify this closed-loop policy

    @property
    def batch(self) -> int:
        """How many results the query gives: one per initial state, or per candidate plan."""
        return len(self.x0) if self.input_sequences is None else len(self.input_sequences)

    @property
    def beliefs(self) -> bool:
        """Whether any initial state is a Gaussian belief."""
        return any(isinstance(x, Belief) for x in self.x0)


def build_set(name: str, spec: Mapping[str, Any]) -> ConvexSet:
    """``{"lower", "upper"}`` (``None`` = unbounded side) or ``{"H", "g"}``; errors name the set's field."""
    try:
        if "H" in spec:
            return Polytope(np.asarray(spec["H"], dtype=float), np.asarray(spec["g"], dtype=float))
        lower = [-math.inf if v is None else v for v in spec["lower"]]
        upper = [math.inf if v is None else v for v in spec["upper"]]
        return Box(np.asarray(lower, dtype=float), np.asarray(upper, dtype=float))
    except InvalidProblem as exc:
        raise exc.within(name) from None


def build(payload: Mapping[str, Any]) -> Query:
    """The payload as worker dataclasses; :class:`InvalidProblem` (naming the field) when inconsistent."""
    problem = build_problem(payload)
    x0 = initial_states(payload["x0"], problem.n)
    U = payload.get("input_sequence")
    Us = payload.get("input_sequences")
    options = Options(**payload.get("options", {}))
    spec = payload.get("policy")
    return Query(problem, x0, payload.get("method", DEFAULT), options,
                 None if U is None else np.asarray(U, dtype=float), None if Us is None else np.asarray(Us, dtype=float),
                 None if spec is None else given_policy(problem, spec))


def build_problem(payload: Mapping[str, Any]) -> Problem:
    """The payload's system, horizon and sets as a :class:`Problem` (:class:`InvalidProblem` naming the field)."""
    sys_spec = payload["system"]
    disturbance = disturbance_from_spec(sys_spec["disturbance"])
    F = sys_spec.get("F")
    system = System(np.asarray(sys_spec["A"], dtype=float), np.asarray(sys_spec["B"], dtype=float),
                    disturbance, None if F is None else np.asarray(F, dtype=float))
    horizon = int(payload["horizon"])
    input_set = build_set("input_set", payload["input_set"])
    if payload.get("tube") is not None:
        tube = tuple(build_set(f"tube[{k}]", s) for k, s in enumerate(payload["tube"]))
        problem = Problem(system, horizon, input_set, tube)
    else:
        safe = build_set("safe_set", payload["safe_set"])
        target = build_set("target_set", payload["target_set"])
        problem = Problem.reach_avoid(system, horizon, input_set, safe, target)
    return problem


def plain(value: Any) -> Any:
    """``value`` as JSON-ready Python data: numpy to lists and scalars, NaN and +-inf to ``None``."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


def run(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Build and solve ``payload``; the response body plus where and when it ran.

    Returns ``{"response": {"method", "results", "timing", "cache", "grid"},
    "worker": {"pid", "started_at"}}`` (``started_at`` is ``time.time()``).
    """
    started = time.time()
    q = build(payload)
    _reserve_memory(q)
    res = solve(q.problem, q.x0, q.method, q.options, q.input_sequence, progress, q.input_sequences, q.policy)
    response = {
        "method": res.method,
        "results": [dataclasses.asdict(r) for r in res.results],
        "timing": dataclasses.asdict(res.timing),
        "cache": {"hit": res.cache_hit, "key": res.cache_key},
        "grid": None if res.grid is None else dataclasses.asdict(res.grid),
    }
    return {"response": plain(response), "worker": {"pid": os.getpid(), "started_at": started}}


def _reserve_memory(q: Query) -> None:
    """Bound the worker's cache by the budget in the options (``memory_mb``, set by the service) and
    evict ahead of this solve's estimated working set (:mod:`worker.engine.support.sizes`)."""
    working = sum(nd.bytes for nd in get(q.method).memory(q.problem, q.options, q.batch, q.beliefs))
    CACHE.configure(int(q.options.memory_mb * 2**20))
    CACHE.make_room(working - CACHE.size_of(("precompute", q.problem.key())))


def initialize() -> None:
    """Worker initializer: import the engines and load (or, after an install, compile) every method's
    kernels now with one tiny query each, so that a worker is warm before ``/readyz`` says ready
    (measured: a cold first query 2.2 s after an install, 0.2-1.2 s with numba's disk cache)."""
    for name in ENGINE_MODULES:
        importlib.import_module(name)
    gaussian = disturbance_from_spec({"type": "gaussian", "mean": [0.0, 0.0], "cov": [[0.01, 0.0], [0.0, 0.01]]})
    square = Box(np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    warm = Problem(System([[1.0, 0.1], [0.0, 1.0]], [[0.005], [0.1]], gaussian), 2,
                   Box(np.array([-1.0]), np.array([1.0])), (square, square))
    for method in REGISTRY:
        solve(warm, np.zeros(2), method, Options(seed=0))
