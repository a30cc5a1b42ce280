"""The public reference problems (chain of integrators, double integrator, CWH rendezvous), built once.

Tests, benchmarks and docs use these builders instead of their own copies:

* :func:`chain` / :func:`chain_problem`: the chain of integrators of the paper
  "Scalable Underapproximation for the Stochastic Reach-Avoid Problem for
  High-Dimensional LTI Systems Using Fourier Transforms" (sampling time 0.1,
  u in [-1, 1], w ~ N(0, 0.01 I), horizon 10);
* :func:`double_integrator`: its n = 2 case with S = [-1, 1]^2, T = [-0.5, 0.5]^2;
* :func:`cwh`: planar Clohessy-Wiltshire-Hill spacecraft rendezvous (the public
  MATLAB toolbox's ``cwhSReachPoint`` / ``cwhSReachSet`` examples): a
  line-of-sight cone as safe set, a small box as target, 5 steps of 20 s.
"""

from __future__ import annotations

from math import factorial
from typing import Any

import numpy as np
from scipy.linalg import expm

from .problem import Gaussian, Problem, System
from .sets import Box, ConvexSet, Polytope

__all__ = ["CWH_X0", "X1", "X2", "as_request", "chain", "chain_problem", "cwh", "cwh_matrices", "double_integrator"]


def chain(n: int, ts: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Chain of integrators (paper eq. 25): A[i][j] = ts^(j-i)/(j-i)!, B[i] = ts^(n-i+1)/(n-i+1)! (1-based i)."""
    A = np.zeros((n, n))
    for i in range(n):
        for j in range(i, n):
            A[i, j] = ts ** (j - i) / factorial(j - i)
    B = np.array([[ts ** (n - i + 1) / factorial(n - i + 1)] for i in range(1, n + 1)])
    return A, B


def chain_problem(n: int, safe: float, target: float, horizon: int = 10, var: float = 0.01) -> Problem:
    """The chain with S = [-safe, safe]^n, T = [-target, target]^n and u in [-1, 1]."""
    A, B = chain(n)
    system = System(A, B, Gaussian(np.zeros(n), var * np.eye(n)))
    ones = np.ones(n)
    return Problem.reach_avoid(system, horizon, Box(-np.ones(1), np.ones(1)), Box(-safe * ones, safe * ones),
                               Box(-target * ones, target * ones))


def double_integrator() -> Problem:
    """The chain with n = 2, S = [-1, 1]^2, T = [-0.5, 0.5]^2."""
    return chain_problem(2, 1.0, 0.5)


X1 = np.array([0.1, 0.9])
X2 = -X1
"""The double integrator's two initial states of the paper (W* about 0.434 for both)."""

_MU = 6.673e-11 * 5.9472e24 / 1000.0 ** 3     # km^3 / s^2
_R0 = 850.0 + 6378.1                          # km
_MASS = 300.0                                 # kg
_TS = 20.0                                    # s


def cwh_matrices(ts: float = _TS) -> tuple[np.ndarray, np.ndarray]:
    """Planar CWH (state x, y, vx, vy; input force / mass) under a zero-order hold of ``ts`` seconds.

    The matrix exponential of the 6-D continuous model [[A_c, B_c], [0, 0]] ts, restricted to
    the planar rows and columns (the out-of-plane motion is decoupled).
    """
    w = np.sqrt(_MU / _R0 ** 3)
    Ac = np.zeros((6, 6))
    Ac[:3, 3:] = np.eye(3)
    Ac[3, 0], Ac[3, 4] = 3.0 * w * w, 2.0 * w
    Ac[4, 3] = -2.0 * w
    Ac[5, 2] = -w * w
    Bc = np.vstack([np.zeros((3, 3)), np.eye(3) / _MASS])
    M = np.zeros((9, 9))
    M[:6, :6], M[:6, 6:] = Ac, Bc
    E = expm(M * ts)
    planar = [0, 1, 3, 4]
    return E[np.ix_(planar, planar)], E[np.ix_(planar, [6, 7])]


def cwh() -> Problem:
    """The CWH rendezvous problem: u in [-0.1, 0.1]^2, w ~ N(0, diag(1e-4, 1e-4, 5e-8, 5e-8)), N = 5.

    Safe set: the line-of-sight cone x + y <= 0, -x + y <= 0, y >= -2, |vx|, |vy| <= 0.5;
    target: [-0.1, 0.1] x [-0.1, 0] x [-0.01, 0.01]^2.
    """
    A, B = cwh_matrices()
    system = System(A, B, Gaussian(np.zeros(4), np.diag([1e-4, 1e-4, 5e-8, 5e-8])))
    safe = Polytope(np.array([[1.0, 1.0, 0, 0], [-1.0, 1.0, 0, 0], [0, -1.0, 0, 0],
                              [0, 0, 1.0, 0], [0, 0, -1.0, 0], [0, 0, 0, 1.0], [0, 0, 0, -1.0]]),
                    np.array([0.0, 0.0, 2.0, 0.5, 0.5, 0.5, 0.5]))
    target = Box(np.array([-0.1, -0.1, -0.01, -0.01]), np.array([0.1, 0.0, 0.01, 0.01]))
    return Problem.reach_avoid(system, 5, Box(np.full(2, -0.1), np.full(2, 0.1)), safe, target)


CWH_X0 = np.array([-0.75, -0.75, 0.0, 0.0])
"""The toolbox's point example (open loop about 0.87)."""


def _set_json(s: ConvexSet) -> dict[str, Any]:
    if isinstance(s, Polytope):
        return {"H": s.H.tolist(), "g": s.g.tolist()}
    assert isinstance(s, Box)
    return {"lower": [v if np.isfinite(v) else None for v in s.lower.tolist()],
            "upper": [v if np.isfinite(v) else None for v in s.upper.tolist()]}


def as_request(problem: Problem, x0: Any = None, **fields: Any) -> dict[str, Any]:
    """A reference problem as the body of ``POST /v1/underapprox`` (time-invariant, Gaussian), plus ``fields``;
    without ``x0`` the problem fields alone (e.g. for ``POST /v1/reach_sets``).

    The reach-avoid form (``safe_set`` + ``target_set``) when the problem was made by
    :meth:`Problem.reach_avoid`, else the ``tube``; ``F`` is given only when it is not the identity.
    """
    d = problem.system.disturbance
    assert isinstance(d, Gaussian), "the reference problems have Gaussian disturbances"
    system: dict[str, Any] = {"A": problem.As[0].tolist(), "B": problem.Bs[0].tolist(),
                              "disturbance": {"type": "gaussian", "mean": d.mean.tolist(), "cov": d.cov.tolist()}}
    if problem.system.F is not None:
        system["F"] = problem.Fs[0].tolist()
    body: dict[str, Any] = {"system": system, "horizon": problem.horizon, "input_set": _set_json(problem.input_set)}
    S, tube = problem.initial_set, problem.tube
    if S is not None and all(k is S for k in tube[:-1]):
        body |= {"safe_set": _set_json(S), "target_set": _set_json(tube[-1])}
    else:
        body["tube"] = [_set_json(k) for k in tube]
    if x0 is not None:
        body["x0"] = np.asarray(x0, dtype=float).tolist()
    return body | fields
