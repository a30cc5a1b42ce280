"""Sampled trajectories of an open-loop plan or an affine disturbance-feedback policy, for pictures.

Each run draws w_0..w_{N-1} with the problem's own sampler, applies
``u_k = sat(offsets[k] + X_k x_0 + sum_{j<k} K_{k,j} e_j)`` (``e_j = F_j w_j``, the innovation;
an open-loop plan is K = 0 and needs no saturation) and records x_0..x_N; it is *safe*
when x0 lies in the initial set (if any) and x_k in K_k for k = 1..N, tested with the
original sets as the plain Monte Carlo check does.  The nominal path is the run with every
w_k at its mean.  This is an illustration, not a certificate: the certified numbers come
from :func:`worker.engine.solve.solve`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .model.problem import Problem
from .solvers.affine import Policy, saturate

__all__ = ["Trajectories", "sample_trajectories"]


@dataclass(frozen=True)
class Trajectories:
    nominal: np.ndarray     # (N + 1, n): x_0..x_N with the disturbance at its mean
    states: np.ndarray      # (S, N + 1, n)
    safe: np.ndarray        # (S,) bool: the run kept to the tube


def sample_trajectories(problem: Problem, x0: np.ndarray, policy: Policy, samples: int,
                        seed: int = 0) -> Trajectories:
    """``samples`` runs of ``policy`` from ``x0`` and the nominal path."""
    rng = np.random.default_rng(seed)
    d = problem.system.disturbance
    E = np.empty((samples, problem.horizon, problem.n))
    for k in range(problem.horizon):
        E[:, k] = d.sample(rng, samples) @ problem.Fs[k].T
    mean = np.array([problem.Fs[k] @ d.mean_vector() for k in range(problem.horizon)])[None]
    nominal, _ = _run(problem, x0, policy, mean)
    states, safe = _run(problem, x0, policy, E)
    return Trajectories(nominal[0], states, safe)


def _run(problem: Problem, x0: np.ndarray, policy: Policy, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S, N, n = E.shape
    KE = (E.reshape(S, N * n) @ policy.feedback.T).reshape(S, N, -1)
    if policy.x0_feedback is not None:      # the initial-state feedback: a constant from a point x0
        KE += (policy.x0_feedback @ np.asarray(x0, float)).reshape(N, -1)
    xs = np.empty((S, N + 1, n))
    xs[:, 0] = x0
    inside = problem.initial_set is None or bool(problem.initial_set.contains(np.asarray(x0, float)))
    ok = np.full(S, inside)
    for k in range(N):
        u = saturate(problem, policy.offsets[k] + KE[:, k])
        xs[:, k + 1] = xs[:, k] @ problem.As[k].T + u @ problem.Bs[k].T + E[:, k]
        ok &= problem.tube[k].contains(xs[:, k + 1])
    return xs, ok
