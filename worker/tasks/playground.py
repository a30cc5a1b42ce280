"""The playground's tasks (``/playground``): the reference examples as request bodies, and sampled
trajectories of a plan or policy (``POST /v1/trajectories``, a :class:`~worker.tasks.payloads.Trajectories`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..engine.methods import DEFAULT
from ..engine.model.problem import Options
from ..engine.model.reference import CWH_X0, X1, as_request, chain_problem, cwh, double_integrator
from ..engine.solvers.affine import Policy, open_loop
from ..engine.trajectories import sample_trajectories
from .context import running
from .payloads import Trajectories, TrajectoriesAnswer
from .query import build_problem, plain

__all__ = ["CHAIN_N", "examples", "trajectories"]

CHAIN_N = 40
"""The chain example: n = 40, S = [-10, 10]^40, T = [-8, 8]^40 from x0 = 2.5 * ones (the paper's Table 1)."""


def examples(_: Any = None) -> dict[str, Any]:
    """The reference problems (:mod:`worker.engine.model.reference`) as ``POST /v1/underapprox`` bodies."""
    bodies = {"double_integrator": as_request(double_integrator(), X1, method=DEFAULT),
              "cwh": as_request(cwh(), CWH_X0, method=DEFAULT),
              "chain": as_request(chain_problem(CHAIN_N, 10.0, 8.0), np.full(CHAIN_N, 2.5), method=DEFAULT)}
    return {"examples": bodies}


def trajectories(payload: Trajectories, progress: Callable[[float], None] | None = None) -> TrajectoriesAnswer:
    """Simulate; the response body (states restricted to ``coordinates``)."""
    problem = build_problem(payload.problem)
    spec = payload.policy
    policy = (open_loop(np.asarray(payload.input_sequence, float), problem.n) if spec is None
              else Policy.from_dict(spec))
    with running(Options(**payload.options), payload.seconds) as task:
        t0 = time.perf_counter()
        runs = sample_trajectories(problem, np.asarray(payload.x0, float), policy, payload.samples, payload.seed)
        coords = payload.coordinates
        body = {"coordinates": coords, "nominal": runs.nominal[:, coords], "trajectories": runs.states[:, :, coords],
                "safe": runs.safe, "safe_fraction": float(runs.safe.mean()),
                "timing": {"queue_s": 0.0, "simulate_s": time.perf_counter() - t0, "total_s": 0.0}}
    return TrajectoriesAnswer(plain(body), task.worker)
