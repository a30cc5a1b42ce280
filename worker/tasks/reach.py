"""The reach-set tasks: typed payloads in (:mod:`worker.tasks.payloads`), typed results out.

The construction is split so that the K rays can run on different workers::

    start(Reach)   -> Anchored (anchor and directions), or ReachAnswer (an empty set)
    rays(Rays)     -> RaysDone (a vertex or None per ray; any grouping)
    finish(Finish) -> ReachAnswer (the hull of the vertices found)

:func:`run` does all three in one process (rays in turn).  Each runs in the task wrapper
(:func:`worker.tasks.context.running`), like every task.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..engine import reach
from ..engine.methods import get
from ..engine.model.problem import Options, Problem
from ..engine.support import stop
from ..engine.support.sizes import Need, reach_result_bytes
from .context import TaskContext, left_until, running
from .payloads import Anchored, Finish, Rays, RaysDone, Reach, ReachAnswer
from .query import build_problem, plain

__all__ = ["check_reach", "finish", "rays", "response", "run", "start"]

Progress = Callable[[float], None]


def _parts(payload: Reach) -> tuple[Problem, reach.Frame, Options]:
    problem = build_problem(payload.problem)
    options = Options(**payload.options)
    reach.check(problem, payload.threshold, payload.method, options)
    sl = payload.slice or {}
    return problem, reach.frame(problem, sl.get("E"), sl.get("f")), options


def _working(problem: Problem, payload: Reach, options: Options) -> list[Need]:
    """A reach set solves one-point queries of its method: their working memory."""
    return get(payload.method).memory(problem, options, 1)


def _anchor_dict(a: reach.Anchor) -> dict[str, Any]:
    return {"x0": a.x0, "lower_bound": a.lower_bound, "input_sequence": a.input_sequence,
            "bound_source": a.bound_source, "status": a.status}


def _anchor_from(d: Mapping[str, Any]) -> reach.Anchor:
    return reach.Anchor(np.asarray(d["x0"], float), float(d["lower_bound"]), np.asarray(d["input_sequence"], float),
                        d.get("bound_source"), d.get("status", "optimal"))


def _vertex_dict(v: reach.Vertex) -> dict[str, Any]:
    return {"x0": v.x0, "direction": v.direction, "step": v.step, "lower_bound": v.lower_bound,
            "input_sequence": v.input_sequence, "bound_source": v.bound_source, "status": v.status,
            "evaluations": v.trials}


def _vertex_from(d: Mapping[str, Any]) -> reach.Vertex:
    return reach.Vertex(np.asarray(d["x0"], float), np.asarray(d["direction"], float), float(d["step"]),
                        float(d["lower_bound"]), np.asarray(d["input_sequence"], float), d.get("bound_source"),
                        d["status"], int(d.get("evaluations", 0)))


def response(rs: reach.ReachSet) -> dict[str, Any]:
    """The response body of a reach set (docs/reach_sets.md), JSON-ready."""
    polytope = None if rs.H is None else {"H": rs.H, "g": rs.g, "E": rs.E, "f": rs.f}
    return plain({"status": rs.status, "message": rs.message, "method": rs.method, "threshold": rs.threshold,
                  "confidence": rs.confidence,
                  "vertex_confidence": reach.vertex_confidence(rs.confidence, rs.directions),
                  "directions": rs.directions,
                  "anchor": None if rs.anchor is None else _anchor_dict(rs.anchor),
                  "vertices": [_vertex_dict(v) for v in rs.vertices], "polytope": polytope,
                  "volume": rs.volume, "timing": rs.timing})


def check_reach(payload: Reach) -> list[Need]:
    """What validation asks of the engine: the problem, threshold, method, options, slice and directions are
    usable (:class:`~worker.engine.model.errors.InvalidProblem` naming the field otherwise); cheap, no solve.
    Returns the response's estimated size (its hull grows steeply with the slice's dimension)."""
    problem, fr, _ = _parts(payload)
    D = reach.directions_for(fr, payload.directions)
    return reach_result_bytes(problem, fr.dim, len(D))


def start(payload: Reach, progress: Progress | None = None) -> Anchored | ReachAnswer:
    """The anchor and the directions, or the whole (empty) answer when nothing reaches the threshold.

    (``progress`` is accepted like every task's and not used: the job's progress counts rays.)"""
    problem, fr, options = _parts(payload)
    with running(options, payload.seconds, _working(problem, payload, options)) as task:
        t0 = time.perf_counter()
        D = reach.directions_for(fr, payload.directions)
        anchor = reach.find_anchor(problem, fr, payload.method, options)
        timing = {"anchor_s": time.perf_counter() - t0}
    if anchor is None or anchor.lower_bound < payload.threshold:
        rs = reach.empty(problem, fr, payload.threshold, payload.method, options, anchor, len(D), timing)
        return ReachAnswer(response(rs), task.worker)
    return Anchored(plain(_anchor_dict(anchor)), plain(D), timing, task.worker)


def _shoot(problem: Problem, payload: Reach, options: Options, anchor: reach.Anchor, D: np.ndarray,
           indices: list[int], task: TaskContext, progress: Progress | None) -> list[dict[str, Any] | None]:
    deadline = task.deadline
    out: list[dict[str, Any] | None] = []
    hint: tuple[float, float] | None = None
    for j, i in enumerate(indices):
        if stop.past(deadline):       # out of time (or told to stop): the remaining rays give no vertex
            out.extend([None] * (len(indices) - j))
            break
        v = reach.shoot(problem, anchor, D[i], payload.threshold, payload.method, options, len(D), deadline, hint)
        hint = v.hint if v is not None and v.hint is not None else hint     # the next ray starts from it
        out.append(None if v is None else plain(_vertex_dict(v)))
        if progress is not None:
            progress((j + 1) / len(indices))
    return out


def rays(payload: Rays, progress: Progress | None = None) -> RaysDone:
    """The vertices of the rays ``payload.rays`` (indices into ``payload.directions``), in order, each
    stopped at ``payload.seconds`` (what is left of the whole construction's budget)."""
    problem, _, options = _parts(payload.reach)
    seconds = left_until(payload.seconds, payload.deadline_at)
    with running(options, seconds, _working(problem, payload.reach, options)) as task:
        cpu = time.process_time()
        vertices = _shoot(problem, payload.reach, options, _anchor_from(payload.anchor),
                          np.asarray(payload.directions, float), payload.rays, task, progress)
    return RaysDone(vertices, time.process_time() - cpu)


def finish(payload: Finish, progress: Progress | None = None) -> ReachAnswer:
    """The hull of the vertices found, and the answer (``progress`` unused, as in :func:`start`)."""
    problem, fr, options = _parts(payload.reach)
    with running(options, payload.seconds) as task:
        rs = reach.assemble(fr, payload.reach.threshold, payload.reach.method, options,
                            _anchor_from(payload.anchor), [_vertex_from(v) for v in payload.vertices],
                            len(payload.directions), dict(payload.timing), payload.timed_out)
    return ReachAnswer(response(rs), task.worker)


def run(payload: Reach, progress: Progress | None = None) -> ReachAnswer:
    """The whole construction in this process."""
    problem, _, options = _parts(payload)
    sl = payload.slice or {}
    with running(options, payload.seconds, _working(problem, payload, options)) as task:
        rs = reach.reach_set(problem, payload.threshold, sl.get("E"), sl.get("f"), payload.directions,
                             payload.method, options, progress=progress)
    return ReachAnswer(response(rs), task.worker)
