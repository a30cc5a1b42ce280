"""The query task: a :class:`~worker.tasks.payloads.Query` in, an :class:`~worker.tasks.payloads.Answer` out.

:func:`build` turns a payload into the engine's objects (their constructors raise
:class:`~worker.engine.model.errors.InvalidProblem` naming the field; the service's validation
calls it too); :func:`solve_query` solves it through the front door inside the task wrapper
(:func:`worker.tasks.context.running`) and returns the response body with no NaN or infinity.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..engine.methods import get
from ..engine.model.belief import Belief, InitialState, initial_states
from ..engine.model.disturbances import disturbance_from_spec
from ..engine.model.errors import InvalidProblem
from ..engine.model.problem import Options, Problem, System
from ..engine.model.sets import Box, ConvexSet, Polytope
from ..engine.solve import solve
from ..engine.solvers.affine import Given, given_policy
from ..engine.support.cache import ByteCache
from .context import left_until, running
from .payloads import Answer, Query

__all__ = ["PROBLEMS", "Built", "build", "build_problem", "build_set", "plain", "solve_query"]


@dataclass(frozen=True, eq=False)
class Built:
    """A query payload as the front door's arguments."""

    problem: Problem
    x0: list[InitialState]
    method: str
    options: Options
    input_sequence: np.ndarray | None
    input_sequences: np.ndarray | None = None
    policy: Given | None = None          # certify this closed-loop policy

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


def build_problem(spec: Mapping[str, Any]) -> Problem:
    """A payload's ``problem`` (system, horizon, sets) as a :class:`Problem` (:class:`InvalidProblem` naming
    the field)."""
    sys_spec = spec["system"]
    disturbance = disturbance_from_spec(sys_spec["disturbance"])
    F = sys_spec.get("F")
    system = System(np.asarray(sys_spec["A"], dtype=float), np.asarray(sys_spec["B"], dtype=float),
                    disturbance, None if F is None else np.asarray(F, dtype=float))
    horizon = int(spec["horizon"])
    input_set = build_set("input_set", spec["input_set"])
    if spec.get("tube") is not None:
        tube = tuple(build_set(f"tube[{k}]", s) for k, s in enumerate(spec["tube"]))
        return Problem(system, horizon, input_set, tube)
    safe = build_set("safe_set", spec["safe_set"])
    target = build_set("target_set", spec["target_set"])
    return Problem.reach_avoid(system, horizon, input_set, safe, target)


def build(payload: Query) -> Built:
    """The payload as engine objects; :class:`InvalidProblem` (naming the field) when inconsistent.

    Built problems are kept by their spec's pickled bytes (in :data:`PROBLEMS`, in the worker and in the
    service's validation alike): a planner asks about one system many times, and building it (checking
    and stacking its matrices, the disturbance's factorization) cost 0.2-0.4 ms of a 1 ms small query."""
    key = pickle.dumps(payload.problem, protocol=pickle.HIGHEST_PROTOCOL)
    problem, _ = PROBLEMS.get_or_build(key, lambda: build_problem(payload.problem), _problem_bytes)
    U, Us, spec = payload.input_sequence, payload.input_sequences, payload.policy
    return Built(problem, initial_states(payload.x0, problem.n), payload.method, Options(**payload.options),
                 None if U is None else np.asarray(U, dtype=float), None if Us is None else np.asarray(Us, dtype=float),
                 None if spec is None else given_policy(problem, spec))


PROBLEMS = ByteCache(64 * 2**20)
"""Built problems by spec, at most 64 MiB of them per process (their per-step matrices)."""


def _problem_bytes(problem: Problem) -> int:
    return problem.As.nbytes + problem.Bs.nbytes + problem.Fs.nbytes + 4096 * (len(problem.tube) + 2)


def plain(value: Any) -> Any:
    """``value`` as JSON-ready Python data: dataclasses to dicts, numpy to lists and scalars, NaN and +-inf
    to ``None`` (a Python float, the elements of the plans, is the common case: it is tested first)."""
    kind = type(value)
    if kind is float:
        return value if math.isfinite(value) else None
    if kind is list or kind is tuple:
        return [plain(v) for v in value]
    if kind is str or kind is int or kind is bool or value is None:
        return value
    if kind is dict:
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, dict):          # subclasses (the exact types are tested above, for speed)
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value) if math.isfinite(value) else None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {name: plain(getattr(value, name)) for name in _field_names(kind)}
    return value


_FIELDS: dict[type, tuple[str, ...]] = {}


def _field_names(kind: type) -> tuple[str, ...]:
    """A dataclass's field names (``dataclasses.fields`` builds them anew at every call)."""
    names = _FIELDS.get(kind)
    if names is None:
        names = _FIELDS[kind] = tuple(f.name for f in dataclasses.fields(kind))
    return names


def solve_query(payload: Query, progress: Callable[[float], None] | None = None) -> Answer:
    """Build and solve ``payload``: the response body ``{"method", "results", "timing", "cache", "grid"}``."""
    q = build(payload)
    seconds = left_until(payload.seconds, payload.deadline_at)
    q.options.time_limit_s = min(q.options.time_limit_s, seconds)
    working = get(q.method).memory(q.problem, q.options, q.batch, q.beliefs)
    with running(q.options, seconds, working, keep=("precompute", q.problem.key())) as task:
        res = solve(q.problem, q.x0, q.method, q.options, q.input_sequence, progress, q.input_sequences, q.policy)
    body = {
        "method": res.method,
        "results": res.results,
        "timing": res.timing,
        "cache": {"hit": res.cache_hit, "key": res.cache_key},
        "grid": res.grid,
    }
    return Answer(plain(body), task.worker, res.cache_hit)
