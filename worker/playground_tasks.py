"""What runs in a worker process for the playground (``/playground``): the reference examples as
request bodies, and sampled trajectories of a plan or policy (``POST /v1/trajectories``).

The trajectories payload is a validated ``POST /v1/trajectories`` body as plain data: the
problem fields of :func:`worker.entry.build_problem` plus ``x0``, ``input_sequence`` or
``policy`` (``{"offsets", "feedback"}``), ``samples``, ``seed`` and ``coordinates``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from .engine.methods import DEFAULT
from .engine.model.reference import CWH_X0, X1, as_request, chain_problem, cwh, double_integrator
from .engine.solvers.affine import Policy, open_loop
from .engine.trajectories import sample_trajectories
from .entry import build_problem, plain

__all__ = ["CHAIN_N", "examples", "trajectories"]

CHAIN_N = 40
"""The chain example: n = 40, S = [-10, 10]^40, T = [-8, 8]^40 from x0 = 2.5 * ones (the paper's Table 1)."""


def examples(_: Any = None) -> dict[str, Any]:
    """The reference problems (:mod:`worker.engine.model.reference`) as ``POST /v1/underapprox`` bodies."""
    bodies = {"double_integrator": as_request(double_integrator(), X1, method=DEFAULT),
              "cwh": as_request(cwh(), CWH_X0, method=DEFAULT),
              "chain": as_request(chain_problem(CHAIN_N, 10.0, 8.0), np.full(CHAIN_N, 2.5), method=DEFAULT)}
    return {"examples": bodies}


def trajectories(payload: Mapping[str, Any], progress: Callable[[float], None] | None = None) -> dict[str, Any]:
    """Simulate; the response body (states restricted to ``coordinates``) plus where and when it ran."""
    started = time.time()
    t0 = time.perf_counter()
    problem = build_problem(payload)
    x0 = np.asarray(payload["x0"], float)
    spec = payload.get("policy")
    policy = (open_loop(np.asarray(payload["input_sequence"], float), problem.n) if spec is None
              else Policy(np.asarray(spec["offsets"], float), np.asarray(spec["feedback"], float)))
    runs = sample_trajectories(problem, x0, policy, int(payload["samples"]), int(payload.get("seed", 0)))
    coords = payload.get("coordinates") or list(range(problem.n))
    response = {"coordinates": coords, "nominal": runs.nominal[:, coords], "trajectories": runs.states[:, :, coords],
                "safe": runs.safe, "safe_fraction": float(runs.safe.mean()),
                "timing": {"queue_s": 0.0, "simulate_s": time.perf_counter() - t0, "total_s": 0.0}}
    return {"response": plain(response), "worker": {"pid": os.getpid(), "started_at": started}}
