"""What runs in a worker process for a reach set: plain payloads in, plain (JSON-ready) results out.

The payload is a validated ``POST /v1/reach_sets`` body as plain data: the problem
fields of :func:`worker.entry.build_problem` plus ``threshold``, ``slice``
(``{"E", "f"}`` or None), ``directions`` (a count or vectors), ``method`` and
``options``.  The construction is split so the K rays can run on different workers:

    start(payload)                      -> {"anchor", "directions", "timing", "worker"}
                                           or {"response", "worker"} (an empty set)
    rays({..payload, "anchor", "rays"}) -> {"vertices": [vertex or None per ray], "cpu_s"}   (any grouping)
    finish({..payload, "anchor", "vertices", "timed_out", "timing"}) -> the response body

:func:`run` does all three in one process (rays in turn).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .engine import reach
from .engine.methods import DEFAULT
from .engine.model.problem import Options, Problem
from .engine.support.sizes import Need, reach_result_bytes
from .entry import build_problem, plain

__all__ = ["check_reach", "finish", "response", "run", "rays", "start"]


def _parts(payload: Mapping[str, Any]) -> tuple[Problem, reach.Frame, Options, float, str]:
    problem = build_problem(payload)
    threshold = float(payload["threshold"])
    method = payload.get("method", DEFAULT)
    options = Options(**payload.get("options", {}))
    reach.check(problem, threshold, method, options)
    sl = payload.get("slice") or {}
    fr = reach.frame(problem, sl.get("E"), sl.get("f"))
    return problem, fr, options, threshold, method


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


def check_reach(payload: Mapping[str, Any]) -> list[Need]:
    """What validation asks of the engine: the problem, threshold, method, slice and directions are usable
    (:class:`~worker.engine.model.errors.InvalidProblem` naming the field otherwise); cheap, no solve.
    Returns the response's estimated size (its hull grows steeply with the slice's dimension)."""
    problem, fr, _, _, _ = _parts(payload)
    D = reach.directions_for(fr, payload.get("directions", 20))
    return reach_result_bytes(problem, fr.dim, len(D))


def start(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The anchor and the directions, or the whole (empty) response when nothing reaches the threshold.

    (``progress`` is accepted like every task's and not used: the job's progress counts rays.)"""
    worker = {"pid": os.getpid(), "started_at": time.time()}
    t0 = time.perf_counter()
    problem, fr, options, threshold, method = _parts(payload)
    D = reach.directions_for(fr, payload.get("directions", 20))
    anchor = reach.find_anchor(problem, fr, method, options)
    timing = {"anchor_s": time.perf_counter() - t0}
    if anchor is None or anchor.lower_bound < threshold:
        return {"response": response(reach.empty(problem, fr, threshold, method, options, anchor, len(D), timing)),
                "worker": worker}
    return plain({"anchor": _anchor_dict(anchor), "directions": D, "timing": timing, "worker": worker})


def rays(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The vertices of the rays ``payload["rays"]`` (indices into ``payload["directions"]``), in order.

    ``options.time_limit_s`` is what is left of the whole construction's budget when this runs.
    """
    problem, _, options, threshold, method = _parts(payload)
    anchor = _anchor_from(payload["anchor"])
    D = np.asarray(payload["directions"], float)
    deadline = time.perf_counter() + options.time_limit_s
    cpu = time.process_time()
    out: list[Any] = []
    hint: tuple[float, float] | None = None
    for j, i in enumerate(payload["rays"]):
        if time.perf_counter() > deadline:       # out of time: the remaining rays give no vertex
            out.extend([None] * (len(payload["rays"]) - j))
            break
        v = reach.shoot(problem, anchor, D[i], threshold, method, options, len(D), deadline, hint)
        hint = v.hint if v is not None and v.hint is not None else hint     # the next ray starts from it
        out.append(None if v is None else _vertex_dict(v))
        if progress is not None:
            progress((j + 1) / len(payload["rays"]))
    return plain({"vertices": out, "cpu_s": time.process_time() - cpu})


def finish(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The hull of the vertices found and the response body (``progress`` unused, as in :func:`start`)."""
    problem, fr, options, threshold, method = _parts(payload)
    anchor = _anchor_from(payload["anchor"])
    vertices = [_vertex_from(v) for v in payload["vertices"]]
    rs = reach.assemble(fr, threshold, method, options, anchor, vertices, len(payload["directions"]),
                        dict(payload.get("timing", {})), bool(payload.get("timed_out", False)))
    return response(rs)


def run(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """The whole construction in this process; the response body."""
    problem, _, options, threshold, method = _parts(payload)
    sl = payload.get("slice") or {}
    rs = reach.reach_set(problem, threshold, sl.get("E"), sl.get("f"), payload.get("directions", 20), method,
                         options, progress=progress)
    return response(rs)
