"""Checks that relate request fields to each other, and the server's limits.

:func:`prepare` turns a structurally valid :class:`UnderapproxRequest` into the
plain payload sent to a worker, or raises :class:`InvalidRequest` with one entry
per problem found, each naming its field.  Three passes:

1. shapes against n (from A), m (from B), p (from F or n) and the horizon, and
   the configured limits (no worker code involved);
2. building the engine's objects (:func:`worker.tasks.query.build`), whose
   constructors check what needs arithmetic: a symmetric PSD covariance;
3. on the built objects: non-empty sets (an LP for a polytope, at most
   ``max_validation_lps`` of them), the given input_sequence inside the input set,
   the DP grid sizes, the worker memory the computation needs
   (:mod:`worker.engine.support.sizes`, against ``worker_memory_mb``) and the response size.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson

from worker.engine.methods import DEFAULT, get
from worker.engine.methods.registry import Method, option_errors
from worker.engine.model.disturbances import DISTURBANCES, disturbance_from_spec
from worker.engine.model.errors import InvalidProblem
from worker.engine.model.options import Options as EngineOptions
from worker.engine.model.sets import Polytope
from worker.engine.solve import check_initial_states, check_input_sequence
from worker.engine.support.costs import reach_seconds
from worker.engine.support.sizes import JSON_NUMBER_BYTES, Need
from worker.tasks.payloads import Query, Reach, Trajectories
from worker.tasks.query import Built, build
from worker.tasks.reach import check_reach

from .models import (
    BoxSet,
    FeedbackPolicy,
    GaussianBelief,
    PolytopeSet,
    ProblemSpec,
    ReachSetRequest,
    SystemSpec,
    TrackingPolicy,
    TrajectoriesRequest,
    UnderapproxRequest,
)
from .settings import Settings

__all__ = ["InvalidRequest", "check_system", "field_path", "prepare", "prepare_reach", "prepare_trajectories"]

Loc = tuple[str | int, ...]


def field_path(loc: Loc) -> str:
    """``("system", "A", 0, 1)`` -> ``"system.A[0][1]"``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


class InvalidRequest(Exception):
    """The request is invalid; ``errors`` are ``{"loc", "msg", "type"}`` dicts (loc without "body")."""

    def __init__(self, errors: list[dict[str, Any]]) -> None:
        super().__init__("; ".join(e["msg"] for e in errors))
        self.errors = errors

    @classmethod
    def from_problem(cls, exc: InvalidProblem) -> InvalidRequest:
        """From the engine's :class:`InvalidProblem` (its ``loc`` is the request field)."""
        return cls([{"loc": exc.path, "msg": str(exc), "type": "value_error"}])


class _Errors:
    def __init__(self) -> None:
        self.items: list[dict[str, Any]] = []

    def add(self, loc: Loc, msg: str, kind: str = "value_error") -> None:
        self.items.append({"loc": loc, "msg": f"{field_path(loc)}: {msg}", "type": kind})

    def limit(self, loc: Loc, msg: str) -> None:
        self.add(loc, msg, "limit_exceeded")

    def engine(self, check: Callable[..., Any], *args: Any) -> None:
        """Run one of the engine's checks; its :class:`InvalidProblem` becomes an entry."""
        try:
            check(*args)
        except InvalidProblem as exc:
            self.items.extend(InvalidRequest.from_problem(exc).errors)


def _is_per_step(value: list[Any]) -> bool:
    return isinstance(value[0][0], list)


def _shape(e: _Errors, loc: Loc, value: list[Any], horizon: int | None, rows: int | None) -> tuple[int, int] | None:
    """Rows and columns of a matrix or of every matrix of a time-varying list (all equal).

    ``horizon=None`` (a system registered on its own) leaves the list's length unchecked.
    """
    mats = [(loc + (k,), M) for k, M in enumerate(value)] if _is_per_step(value) else [(loc, value)]
    if _is_per_step(value) and horizon is not None and len(value) != horizon:
        e.add(loc, f"a time-varying list needs {horizon} matrices (the horizon), got {len(value)}")
        return None
    shape: tuple[int, int] | None = None
    for mloc, M in mats:
        cols = len(M[0])
        for i, row in enumerate(M):
            if len(row) != cols:
                e.add(mloc + (i,), f"expected {cols} entries like row 0, got {len(row)}")
                return None
        if rows is not None and len(M) != rows:
            e.add(mloc, f"expected {rows} rows (n = {rows}), got {len(M)}")
            return None
        if shape is not None and (len(M), cols) != shape:
            e.add(mloc, f"expected {shape[0]} x {shape[1]} like the first matrix, got {len(M)} x {cols}")
            return None
        shape = (len(M), cols)
    return shape


def _check_set(e: _Errors, loc: Loc, s: BoxSet | PolytopeSet, dim: int, what: str) -> None:
    if isinstance(s, BoxSet):
        if len(s.lower) != dim:
            e.add(loc + ("lower",), f"expected {dim} bounds ({what}), got {len(s.lower)}")
        if len(s.upper) != dim:
            e.add(loc + ("upper",), f"expected {dim} bounds ({what}), got {len(s.upper)}")
        for i, (lo, hi) in enumerate(zip(s.lower, s.upper, strict=False)):
            if lo is not None and hi is not None and lo > hi:
                e.add(loc, f"the box is empty: lower[{i}] = {lo:g} > upper[{i}] = {hi:g}")
                break
        return
    for i, row in enumerate(s.H):
        if len(row) != dim:
            e.add(loc + ("H", i), f"expected {dim} columns ({what}), got {len(row)}")
            return
    if len(s.g) != len(s.H):
        e.add(loc + ("g",), f"expected {len(s.H)} entries (the rows of H), got {len(s.g)}")


def _check_shapes(req: UnderapproxRequest, lim: Settings) -> list[dict[str, Any]]:
    e = _Errors()
    N = req.horizon
    if N > lim.max_horizon:
        e.limit(("horizon",), f"at most {lim.max_horizon} steps (server limit max_horizon), got {N}")
        return e.items
    system = req.system
    assert isinstance(system, SystemSpec), "a registered system is resolved before validation"
    dims = _check_system(e, system, N, lim)
    if dims is None:
        return e.items
    n, m = dims
    if n * N > lim.max_dim_horizon:
        e.limit(("horizon",), f"n * horizon = {n} * {N} = {n * N} is over the server limit "
                f"max_dim_horizon = {lim.max_dim_horizon}")
    if m is not None:
        _check_set(e, ("input_set",), req.input_set, m, f"m = {m}")
    if req.tube is not None:
        if req.safe_set is not None or req.target_set is not None:
            e.add(("tube",), "give either safe_set and target_set, or tube, not both")
        if len(req.tube) != N:
            e.add(("tube",), f"expected {N} sets (one per step, the horizon), got {len(req.tube)}")
        for k, s in enumerate(req.tube):
            _check_set(e, ("tube", k), s, n, f"n = {n}")
    else:
        for name in ("safe_set", "target_set"):
            s = getattr(req, name)
            if s is None:
                e.add((name,), "required (or give tube instead of safe_set and target_set)", "missing")
            else:
                _check_set(e, (name,), s, n, f"n = {n}")
    method = get(req.method)
    _check_x0(e, req, lim, method, n)
    why = method.disturbance_error(system.disturbance.type)
    if why is not None:
        e.add(("method",), why)
    plans: list[tuple[str, list[list[float]]]] = []
    if req.input_sequence is not None:
        plans.append(("input_sequence", req.input_sequence))
    if req.input_sequences is not None:
        if req.input_sequence is not None:
            e.add(("input_sequences",), "give input_sequence or input_sequences, not both")
        if len(req.input_sequences) > lim.max_batch:
            e.limit(("input_sequences",), f"{len(req.input_sequences)} candidate plans is over the server limit "
                    f"max_batch = {lim.max_batch}")
        if isinstance(req.x0, list) and isinstance(req.x0[0], list | GaussianBelief):
            e.add(("x0",), "candidate plans (input_sequences) are for one initial state, got a list")
        plans += [(f"input_sequences[{i}]", U) for i, U in enumerate(req.input_sequences)]
    for loc, U in plans if m is not None else []:
        before = len(e.items)
        e.engine(check_input_sequence, method, U, N, m, loc)
        if len(e.items) > before:
            break
    if req.policy is not None:
        _check_given_policy(e, req, N, n, m)
    _check_options(e, req, lim)
    return e.items


def _check_given_policy(e: _Errors, req: UnderapproxRequest, N: int, n: int, m: int | None) -> None:
    """A given closed-loop policy: a method that certifies one, and every array of the shape N, n and m ask for
    (the engine checks finiteness again and the causality of ``feedback``)."""
    why = get(req.method).policy_error()
    if why is not None:
        e.add(("policy",), why)
        return
    if m is None:
        return
    pol = req.policy
    if isinstance(pol, FeedbackPolicy):
        box = isinstance(req.input_set, BoxSet)
        if pol.saturation is not None and pol.saturation != ("clip" if box else "radial"):
            e.add(("policy", "saturation"), f"the input set is a {'box' if box else 'polytope'}: its saturation is "
                  f"{'clip' if box else 'radial'}")
        if pol.centre is not None and len(pol.centre) != m:
            e.add(("policy", "centre"), f"expected {m} entries (m), got {len(pol.centre)}")
    shapes: dict[str, tuple[int, ...]] = (
        {"u_ref": (N, m), "x_ref": (N, n), "gain": (N, m, n)} if isinstance(pol, TrackingPolicy)
        else {"offsets": (N, m), "feedback": (N * m, N * n), "x0_feedback": (N * m, n)})
    for name, shape in shapes.items():
        value = getattr(pol, name)
        if value is None:
            continue
        if len(value) != shape[0]:
            e.add(("policy", name), f"expected {shape[0]} rows, got {len(value)}")
            continue
        for k, row in enumerate(value):
            if len(shape) == 3:
                if len(row) != shape[1] or any(len(r) != shape[2] for r in row):
                    e.add(("policy", name, k), f"expected a {shape[1]} x {shape[2]} matrix (m x n)")
                    break
            elif len(row) != shape[1]:
                e.add(("policy", name, k), f"expected {shape[1]} entries, got {len(row)}")
                break


def _check_x0(e: _Errors, req: UnderapproxRequest, lim: Settings, method: Method, n: int) -> None:
    """How many initial states (the server's limit); their lengths and kinds (a belief only for methods that take
    them) are the engine's check (:func:`worker.engine.solve.check_initial_states`)."""
    many = isinstance(req.x0, list) and isinstance(req.x0[0], list | GaussianBelief)
    count = len(req.x0) if many and isinstance(req.x0, list) else 1
    if count > lim.max_batch:
        e.limit(("x0",), f"{count} initial states is over the server limit max_batch = {lim.max_batch}")
        return
    e.engine(check_initial_states, method, req.model_dump(include={"x0"})["x0"], n)


def _check_system(e: _Errors, sysm: SystemSpec, N: int | None, lim: Settings) -> tuple[int, int | None] | None:
    """Shapes of A, B, F and the disturbance against each other; ``(n, m)``, or None if A is unusable."""
    shape_a = _shape(e, ("system", "A"), sysm.A, N, None)
    if shape_a is None:
        return None
    n = shape_a[0]
    if shape_a[1] != n:
        e.add(("system", "A"), f"must be square, got {shape_a[0]} x {shape_a[1]}")
        return None
    if n > lim.max_dim:
        e.limit(("system", "A"), f"state dimension {n} is over the server limit max_dim = {lim.max_dim}")
    shape_b = _shape(e, ("system", "B"), sysm.B, N, n)
    m = shape_b[1] if shape_b else None
    if m is not None and m > lim.max_dim:
        e.limit(("system", "B"), f"input dimension {m} is over the server limit max_dim = {lim.max_dim}")
    p: int | None = n
    if sysm.F is not None:
        shape_f = _shape(e, ("system", "F"), sysm.F, N, n)
        p = shape_f[1] if shape_f else None
        if p is not None and p > lim.max_dim:
            e.limit(("system", "F"), f"disturbance dimension {p} is over the server limit max_dim = {lim.max_dim}")
    if p is not None:
        _check_disturbance(e, sysm.disturbance, p, "the columns of F" if sysm.F is not None else "n, F omitted")
    return n, m


def _check_disturbance(e: _Errors, dist: Any, p: int, src: str) -> None:
    """Every field of the disturbance has the size its ``FIELDS`` shape asks for (p entries, p x p, ...)."""
    loc = ("system", "disturbance")

    def vector(name: str, v: list[float], where: Loc = ()) -> None:
        if len(v) != p:
            e.add(loc + (name, *where), f"expected {p} entries ({src}), got {len(v)}")

    def square(name: str, M: list[list[float]], where: Loc = ()) -> None:
        if len(M) != p or any(len(r) != p for r in M):
            e.add(loc + (name, *where), f"expected a {p} x {p} matrix ({src})")

    fields = DISTURBANCES[dist.type].FIELDS
    per_component = [name for name, shape in fields.items() if shape in ("vectors", "squares")]
    for name, shape in fields.items():
        value = getattr(dist, name)
        if shape == "weights" and any(len(getattr(dist, other)) != len(value) for other in per_component):
            e.add(loc + (name,), f"{' and '.join(per_component)} need one entry per weight ({len(value)}), got "
                  f"{' and '.join(str(len(getattr(dist, other))) for other in per_component)}")
        elif shape == "vector":
            vector(name, value)
        elif shape == "square":
            square(name, value)
        elif shape == "vectors":
            for i, v in enumerate(value):
                vector(name, v, (i,))
        elif shape == "squares":
            for i, M in enumerate(value):
                square(name, M, (i,))
        elif shape == "rows":
            for i, row in enumerate(value):
                if len(row) != p:
                    e.add(loc + (name, i), f"expected {p} entries ({src}), got {len(row)}")
                    break


def check_system(sysm: SystemSpec, limits: Settings) -> None:
    """A system on its own (to register it): shapes, limits and a PSD covariance; :class:`InvalidRequest`."""
    e = _Errors()
    _check_system(e, sysm, None, limits)
    if e.items:
        raise InvalidRequest(e.items)
    try:
        disturbance_from_spec(sysm.disturbance.model_dump())
    except InvalidProblem as exc:
        raise InvalidRequest.from_problem(exc) from None


def _check_options(e: _Errors, req: UnderapproxRequest, lim: Settings) -> None:
    """The server's limits on options (their own bounds are the engine's, checked with the method)."""
    o = req.options
    if o.time_limit_s > lim.max_time_limit_s:
        e.limit(("options", "time_limit_s"), f"at most {lim.max_time_limit_s:g} s (server limit "
                f"max_time_limit_s), got {o.time_limit_s:g}")
    if o.mc_samples > lim.max_mc_samples:
        e.limit(("options", "mc_samples"), f"at most {lim.max_mc_samples} (server limit max_mc_samples), "
                f"got {o.mc_samples}")


def _check_built(q: Built, req: UnderapproxRequest, lim: Settings) -> list[dict[str, Any]]:
    e = _Errors()
    p = q.problem
    method = get(q.method)
    named = [("input_set",), *([("tube", k) for k in range(len(p.tube))] if req.tube is not None
                              else [("safe_set",), ("target_set",)])]
    sets = [p.input_set, *(p.tube if req.tube is not None else (p.initial_set, p.tube[-1]))]
    polytopes = {s.key(): (loc, s) for loc, s in zip(named, sets, strict=True) if isinstance(s, Polytope)}
    lps = len(polytopes) * (1 + (4 * p.n if method.bounded_sets else 0))   # emptiness; bounding boxes
    if lps > lim.max_validation_lps:
        e.limit(named[1][:1], f"{len(polytopes)} distinct polytopes need {lps} linear programs to check, over "
                f"the server limit max_validation_lps = {lim.max_validation_lps}; use boxes or fewer distinct sets")
        return e.items
    for loc, poly in polytopes.values():
        if poly.is_empty():
            e.add(loc, "the polytope H x <= g is empty")
    if e.items:
        return e.items
    if q.input_sequence is not None and not p.input_feasible(q.input_sequence):
        e.add(("input_sequence",), "a row lies outside the input set")
    for i, U in enumerate(q.input_sequences if q.input_sequences is not None else []):
        if not p.input_feasible(U):
            e.add(("input_sequences", i), "a row lies outside the input set")
            break
    if method.bounded_sets:
        for loc, s in zip(named, sets, strict=True):
            box = s.bounding_box()
            if not (np.isfinite(box.lower).all() and np.isfinite(box.upper).all()):
                e.add(loc, f"method {method.name} needs bounded sets")
                return e.items
    _check_counts(e, method, q, lim)
    if not e.items:
        _check_sizes(e, method, q, lim)
    return e.items


def _loc(dotted: str) -> Loc:
    return tuple(dotted.split("."))


def _check_counts(e: _Errors, method: Method, q: Built, lim: Settings) -> None:
    """The method's own checks and the counts it declares (DP: its grids) against the server's limits."""
    try:
        counts = method.counts(q.problem, q.options)
    except InvalidProblem as exc:
        e.items.extend(InvalidRequest.from_problem(exc).errors)
        return
    for c in counts:
        limit = getattr(lim, c.limit)
        if c.value > limit:
            e.limit(_loc(c.loc), f"{c.what} would be {c.value:,}, over the server limit {c.limit} = {limit:,}; "
                    "use a coarser spacing")


def _mb(n: float) -> str:
    return f"{n / 2**20:,.1f} MB"


def _check_sizes(e: _Errors, method: Method, q: Built, lim: Settings) -> None:
    """The memory a worker would need and the size of the answer, against the budget and the limit."""
    batch = q.batch
    memory = sorted(method.memory(q.problem, q.options, batch, q.beliefs), key=lambda nd: -nd.bytes)
    total = sum(nd.bytes for nd in memory)
    if total > lim.worker_memory_mb * 2**20:
        parts = "; ".join(f"{nd.loc}: {nd.what}: {_mb(nd.bytes)}" for nd in memory)
        e.limit(_loc(memory[0].loc), f"the computation would need about {_mb(total)} of worker memory, over the "
                f"server's per-worker budget worker_memory_mb = {lim.worker_memory_mb:,} ({parts})")
    _check_answer(e, method.result_size(q.problem, q.options, batch, q.beliefs), lim)


def _check_answer(e: _Errors, answer: list[Need], lim: Settings) -> None:
    """The estimated size of the response against ``max_result_mb``, naming its largest part's field."""
    size = sum(nd.bytes for nd in answer)
    if size > lim.max_result_mb * 2**20:
        big = max(answer, key=lambda nd: nd.bytes)
        e.limit(_loc(big.loc), f"the response would be about {_mb(size)}, over the server limit max_result_mb = "
                f"{lim.max_result_mb:g} ({big.what}: {_mb(big.bytes)})")


def _check_options_read(e: _Errors, options: Any, reads: frozenset[str], what: str) -> None:
    """The engine's checks of the options (:func:`worker.engine.methods.registry.option_errors`): each within
    its bounds, and none given that ``what`` does not read (an error, not silently ignored)."""
    values = EngineOptions(**options.model_dump())
    for exc in option_errors(values, reads, what, options.model_fields_set):
        kind = "extra_forbidden" if exc.msg.startswith("does not apply") else "value_error"
        e.items.extend({**item, "type": kind} for item in InvalidRequest.from_problem(exc).errors)


def prepare(req: UnderapproxRequest, limits: Settings, *, reach: bool = False) -> Query:
    """The worker payload for ``req``; :class:`InvalidRequest` naming every field at fault.

    ``reach``: ``req`` is a reach set's probe, whose options are those its method reads in a reach set.
    """
    e = _Errors()
    method = get(req.method)
    if reach:
        assert method.reach_options is not None, "the request model admits only methods that build reach sets"
        _check_options_read(e, req.options, method.reach_options, f"a reach set with method {method.name!r}")
    else:
        _check_options_read(e, req.options, method.options, f"method {method.name!r}")
    errors = e.items + _check_shapes(req, limits)
    if errors:
        raise InvalidRequest(errors)
    body = req.model_dump(mode="python")
    payload = Query.from_body(body, memory_mb=float(limits.worker_memory_mb))
    key = _PASSED.key(body, reach, limits)
    passed = _PASSED.get(key)
    if passed is not None:
        return dataclasses.replace(payload, seconds=passed[0], cost_s=passed[1])
    try:
        query = build(payload)
    except InvalidProblem as exc:
        raise InvalidRequest.from_problem(exc) from None
    errors = _check_built(query, req, limits)
    if errors:
        raise InvalidRequest(errors)
    seconds = method.seconds(query.problem, query.options, query.batch)
    cost = min(method.cost(query.problem, query.options, query.batch), seconds)
    _PASSED.put(key, (seconds, cost))
    return dataclasses.replace(payload, seconds=seconds, cost_s=cost)


class _Passed:
    """The requests whose checks on the built problem passed, by a digest of all but their points, with
    the method's time estimates (how long it may run, how long it is predicted to run).

    Those checks (the covariance's eigenvalues, the polytopes' linear programs, the sizes) depend on
    the problem, the method, the options and the batch size, not on where the points are (their
    shapes are checked before): a planner asking about the same system again skips them (measured:
    2.4 ms of a 2.6 ms validation of the double integrator).  Initial states that are not all plain
    points (beliefs, whose covariances are checked) are part of the digest.
    """

    size = 4096

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seen: OrderedDict[bytes, tuple[float, float]] = OrderedDict()     # (seconds, cost)

    @staticmethod
    def key(body: dict[str, Any], reach: bool, limits: Settings) -> bytes:
        x0 = body.get("x0")
        batch = len(x0) if isinstance(x0, list) and x0 and isinstance(x0[0], list) else 1
        rest = {k: v for k, v in body.items() if k != "x0"} if _points(x0) else body
        try:
            text = orjson.dumps([rest, batch, reach, id(limits)], option=orjson.OPT_SERIALIZE_NUMPY)
        except TypeError:           # something orjson cannot write: checked every time
            return b""
        return hashlib.blake2b(text, digest_size=20).digest()

    def get(self, key: bytes) -> tuple[float, float] | None:
        with self._lock:
            passed = self._seen.get(key) if key else None
            if passed is not None:
                self._seen.move_to_end(key)
            return passed

    def put(self, key: bytes, passed: tuple[float, float]) -> None:
        if not key:
            return
        with self._lock:
            self._seen[key] = passed
            if len(self._seen) > self.size:
                self._seen.popitem(last=False)


def _points(x0: Any) -> bool:
    """Whether ``x0`` is one point or a list of points (numbers only)."""
    if not isinstance(x0, list):
        return False
    rows = x0 if x0 and isinstance(x0[0], list) else [x0]
    return all(isinstance(row, list) and all(type(v) in (int, float) for v in row) for row in rows)


_PASSED = _Passed()


def prepare_reach(req: ReachSetRequest, limits: Settings) -> Reach:
    """The worker payload for a reach set; :class:`InvalidRequest` naming every field at fault.

    The problem is checked as the one-point query (same method and options) every ray
    evaluation is, then the slice and the directions: shapes here, consistency (E x0 = f
    solvable, directions nonzero and in the slice) by the engine.
    """
    A = req.system.A if isinstance(req.system, SystemSpec) else [[0.0]]
    first_row: Any = A[0][0] if _is_per_step(A) else A[0]     # the first row of A (of A_0 if time-varying)
    n = len(first_row)
    fields = req.model_dump(include=set(UnderapproxRequest.model_fields) - {"x0", "input_sequence",
                                                                              "input_sequences", "policy"})
    probe = UnderapproxRequest.model_validate({**fields, "system": req.system, "x0": [0.0] * n})
    probe.options = req.options.model_copy()        # keeps which options the client set
    query = prepare(probe, limits, reach=True)
    e = _Errors()
    if req.slice is not None:
        for i, row in enumerate(req.slice.E):
            if len(row) != n:
                e.add(("slice", "E", i), f"expected {n} entries (n), got {len(row)}")
                break
        if len(req.slice.f) != len(req.slice.E):
            e.add(("slice", "f"), f"expected {len(req.slice.E)} entries (the rows of E), got {len(req.slice.f)}")
    if isinstance(req.directions, list):
        for i, d in enumerate(req.directions):
            if len(d) != n:
                e.add(("directions", i), f"expected {n} entries (n), got {len(d)}")
                break
    if e.items:
        raise InvalidRequest(e.items)
    payload = Reach(query.problem, req.threshold, req.method, query.options, req.directions,
                    None if req.slice is None else req.slice.model_dump(), query.seconds)
    try:
        answer = check_reach(payload)
    except InvalidProblem as exc:
        raise InvalidRequest.from_problem(exc) from None
    _check_answer(e, answer, limits)
    if e.items:
        raise InvalidRequest(e.items)
    count = req.directions if isinstance(req.directions, int) else len(req.directions)
    return dataclasses.replace(payload, cost_s=reach_seconds(query.cost_s, count, EngineOptions(**query.options)))


def _check_policy(e: _Errors, req: TrajectoriesRequest, N: int, n: int, m: int) -> None:
    """Exactly one of input_sequence and policy; a policy's shapes, and its feedback causal (K_{k,j} = 0, j >= k)."""
    if (req.input_sequence is None) == (req.policy is None):
        e.add(("policy",) if req.policy is not None else ("input_sequence",),
              "give either input_sequence (a plan) or policy (an affine policy), not both" if req.policy is not None
              else "required: give input_sequence (a plan) or policy (an affine policy)", "missing")
        return
    if req.policy is None:
        return
    loc = ("policy", "offsets")
    if len(req.policy.offsets) != N or any(len(row) != m for row in req.policy.offsets):
        e.add(loc, f"expected {N} rows (the horizon) of {m} entries (m)")
    loc = ("policy", "feedback")
    K = req.policy.feedback
    if len(K) != N * m or any(len(row) != N * n for row in K):
        e.add(loc, f"expected {N * m} rows (horizon * m) of {N * n} entries (horizon * n)")
        return
    for r, row in enumerate(K):
        if any(row[(r // m) * n:]):
            e.add(loc + (r,), f"must be causal: the input at step {r // m} may use innovations before it only "
                  f"(entries from column {(r // m) * n} on must be 0)")
            return
    X = req.policy.x0_feedback
    if X is not None and (len(X) != N * m or any(len(row) != n for row in X)):
        e.add(("policy", "x0_feedback"), f"expected {N * m} rows (horizon * m) of {n} entries (n)")


def prepare_trajectories(req: TrajectoriesRequest, limits: Settings) -> Trajectories:
    """The worker payload for sampled trajectories; :class:`InvalidRequest` naming every field at fault.

    The problem, x0 and a given plan are checked as the one-point ``ftbu`` query certifying that plan
    would be; then the policy, the sample count and the response size.
    """
    fields = req.model_dump(include=set(ProblemSpec.model_fields))
    probe = UnderapproxRequest.model_validate({**fields, "system": req.system, "x0": req.x0,
                                               "input_sequence": req.input_sequence, "method": DEFAULT})
    query = prepare(probe, limits)
    p = build(query).problem
    e = _Errors()
    _check_policy(e, req, p.horizon, p.n, p.m)
    if req.samples > limits.max_trajectories:
        e.limit(("samples",), f"at most {limits.max_trajectories} (server limit max_trajectories), got {req.samples}")
    coords = req.coordinates or list(range(p.n))
    for i, c in enumerate(coords):
        if c >= p.n:
            e.add(("coordinates", i), f"must be a state coordinate below n = {p.n}, got {c}")
            break
    if len(set(coords)) != len(coords):
        e.add(("coordinates",), "must not repeat a coordinate")
    runs = JSON_NUMBER_BYTES * req.samples * (p.horizon + 1) * len(coords)
    _check_answer(e, [Need("samples", f"{req.samples} runs of {p.horizon + 1} states of {len(coords)} coordinates",
                           runs)], limits)
    if e.items:
        raise InvalidRequest(e.items)
    return Trajectories(query.problem, query.x0, req.samples, coords, query.options, query.input_sequence,
                        None if req.policy is None else req.policy.model_dump(), req.seed, query.seconds)
