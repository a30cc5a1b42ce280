"""Per-problem precomputation, kept in the worker's byte-bounded cache (:mod:`worker.engine.support.cache`).

Everything here depends on (system, horizon, sets) only, never on x0 or U, so
one :class:`Precomputed` serves every query on the same problem.  For step k
(x_{k+1} = A_k x_k + B_k u_k + F_k mu + G_k z_k, G_k = F_k L, z_k ~ N(0, I_r)):

* the tube set K_{k+1} as interval rows ``lo <= C x <= hi``;
* the LQ factor of ``C G_k``: ``C G_k = T Q^T`` with T lower-trapezoidal, so in
  whitened variables ``z' = Q^T z`` row i of the constraint involves only
  z'_0..z'_{j_i}; rows are grouped by their last nonzero j_i (Genz's
  separation of variables for singular covariances);
* the stacked mean maps and per-row standard deviations used by Boole's bound.

A Gaussian belief x0 ~ N(m, S0) (:func:`with_belief`) keeps all of it: every
stacked row gains the variance of its x0 term and K_0 becomes the first rows;
the row covariance is still independent of the plan.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..model.belief import Belief
from ..model.disturbances import Gaussian
from ..model.errors import InvalidProblem
from ..model.problem import Problem
from ..model.sets import Intervals, intervals_of
from . import stop
from .cache import CACHE, nbytes
from .sizes import precompute_bytes

__all__ = ["Step", "StackedRows", "Precomputed", "precompute", "cached_precompute", "held_bytes", "with_belief"]

_ZERO_TOL = 1e-10  # |T_ij| below this times the row norm counts as zero


@dataclass(frozen=True)
class VariableRows:
    """Rows of one step whose last nonzero whitened coefficient is variable ``j``."""

    j: int
    rows: np.ndarray     # row indices into the step's interval constraints
    pivot: np.ndarray    # T[rows, j], nonzero
    prev: np.ndarray     # T[rows, :j]


@dataclass(frozen=True)
class Step:
    """The constraint and noise data of one transition (k -> k+1)."""

    A: np.ndarray
    B: np.ndarray
    c: np.ndarray            # F_k mu
    GQ: np.ndarray           # G_k Q: maps whitened z' to the state increment
    intervals: Intervals     # K_{k+1}
    variables: tuple[VariableRows, ...]
    fixed_rows: np.ndarray   # rows with no noise at all: deterministic checks
    r: int


@dataclass(frozen=True)
class Precomputed:
    key: str
    n: int
    m: int
    N: int
    steps: tuple[Step, ...]
    dim: int                  # total whitened dimension N * r (the integration dimension)
    mean_x0: np.ndarray       # (N, n, n): d x_k / d x0
    mean_U: np.ndarray        # (N, n, N*m): d x_k / d U (U flattened row-major)
    mean_c: np.ndarray        # (N, n): constant part of E[x_k]
    rows: StackedRows         # every interval row of every step, for Boole's bound
    seconds: float
    x0_cov: np.ndarray | None = None   # a belief's covariance (with_belief): the time-ordered kernel does not apply
    lead_rows: int = 0        # with a belief: the rows of K_0, stacked before the steps' rows
    _derived: dict = field(default_factory=dict, repr=False, compare=False)

    def derived(self, name: str, build: Callable[[], Any]) -> Any:
        """Data derived from this precomputation by another module (the kernels' packed arrays, the
        row covariance), built on first use and kept as long as this object is cached."""
        if name not in self._derived:
            self._derived[name] = build()       # a rare concurrent double build is harmless
        return self._derived[name]


@dataclass(frozen=True)
class StackedRows:
    """All interval rows ``lo <= c^T x_k <= hi``: mean ``x0_map x0 + U_map U + const``, std ``std``."""

    x0_map: np.ndarray   # (R, n)
    U_map: np.ndarray    # (R, N*m)
    const: np.ndarray    # (R,)
    lo: np.ndarray
    hi: np.ndarray
    std: np.ndarray


def _step(A: np.ndarray, B: np.ndarray, F: np.ndarray, mu: np.ndarray, L: np.ndarray,
          intervals: Intervals) -> Step:
    G = F @ L                                  # n x r
    r = G.shape[1]
    M = intervals.C @ G                        # q x r
    q = M.shape[0]
    if r == 0 or q == 0:
        Q = np.eye(r)
        T = np.zeros((q, r))
    else:
        Q, R = np.linalg.qr(M.T, mode="complete")   # M^T = Q R, so M = R^T Q^T
        T = R.T                                      # q x r, lower-trapezoidal
    norms = np.linalg.norm(T, axis=1)
    last = np.full(q, -1)
    for i in range(q):
        nz = np.flatnonzero(np.abs(T[i]) > _ZERO_TOL * max(norms[i], 1e-300))
        if nz.size and norms[i] > _ZERO_TOL * (1.0 + np.abs(M[i]).max()):
            last[i] = nz[-1]
    variables = []
    for j in range(r):
        rows = np.flatnonzero(last == j)
        if rows.size:
            variables.append(VariableRows(j, rows, T[rows, j].copy(), T[rows, :j].copy()))
    return Step(A=A, B=B, c=F @ mu, GQ=G @ Q, intervals=intervals, variables=tuple(variables),
                fixed_rows=np.flatnonzero(last < 0), r=r)


def _check_time(deadline: float | None, k: int, N: int) -> None:
    if stop.past(math.inf if deadline is None else deadline):
        raise stop.stopped(f"the precomputation did not finish within the time limit ({k} of {N} steps "
                           "done); allow a longer time_limit_s")


def precompute(problem: Problem, deadline: float | None = None) -> Precomputed:
    """Build the per-problem matrices (O(N (n^3 + q n r)), no nN x nN factorization).

    Past ``deadline`` (a ``time.perf_counter()`` value) it stops between steps with
    :class:`~worker.engine.model.problem.TimeLimitExceeded` (:class:`.stop.Cancelled` when cancelled).
    """
    t0 = time.perf_counter()
    d = problem.system.disturbance
    assert isinstance(d, Gaussian), "the exact estimators are for Gaussian disturbances"
    L = d.sqrt()
    n, m, N = problem.n, problem.m, problem.horizon
    built = []
    for k in range(N):
        _check_time(deadline, k, 2 * N)
        built.append(_step(problem.As[k], problem.Bs[k], problem.Fs[k], d.mean, L, intervals_of(problem.tube[k])))
    steps = tuple(built)
    mean_x0 = np.empty((N, n, n))
    mean_U = np.zeros((N, n, N * m))
    mean_c = np.empty((N, n))
    parts: list[tuple[np.ndarray, ...]] = []
    Phi, Psi, c, S = np.eye(n), np.zeros((n, N * m)), np.zeros(n), np.zeros((n, n))
    with np.errstate(over="ignore", invalid="ignore"):     # an overflow is reported just below
        for k, st in enumerate(steps):
            _check_time(deadline, N + k, 2 * N)
            Phi = st.A @ Phi
            Psi = st.A @ Psi
            Psi[:, k * m:(k + 1) * m] += st.B
            c = st.A @ c + st.c
            S = st.A @ S @ st.A.T + st.GQ @ st.GQ.T
            mean_x0[k], mean_U[k], mean_c[k] = Phi, Psi, c
            C = st.intervals.C
            parts.append((C @ Phi, C @ Psi, C @ c, st.intervals.lo, st.intervals.hi,
                          np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", C, S, C), 0.0))))
    if not all(np.isfinite(a).all() for a in (mean_x0, mean_U, mean_c, S) + tuple(p[5] for p in parts)):
        raise InvalidProblem("system", "the dynamics overflow double precision over the horizon "
                         "(state means or covariances reach inf/NaN); rescale the state or shorten the horizon")
    rows = StackedRows(*(np.concatenate(col) if col[0].ndim == 1 else np.vstack(col) for col in zip(*parts,
                                                                                                     strict=True)))
    return Precomputed(key=problem.key(), n=n, m=m, N=N, steps=steps,
                       dim=sum(st.r for st in steps), mean_x0=mean_x0, mean_U=mean_U, mean_c=mean_c,
                       rows=rows, seconds=time.perf_counter() - t0)


def with_belief(pre: Precomputed, problem: Problem, belief: Belief) -> Precomputed:
    """``pre`` for x0 ~ N(mean, cov): the rows' x0 term becomes random, and x0 in K_0 (the problem's
    initial set, if any) is one more block of rows, first.

    Row i's value is ``x0_map_i x0 + U_map_i U + const_i + noise``; with x0 random its variance gains
    ``x0_map_i S0 x0_map_i^T`` (Boole's ``std``), and the row covariance gains ``x0_map S0 x0_map^T``
    (added by :func:`worker.engine.estimators.dense.row_covariance`), neither depending on the plan.
    Queries pass the belief's mean where a point x0 goes.  Cached per (problem, covariance).
    """
    def build() -> Precomputed:
        r = pre.rows
        parts = [r]
        if problem.initial_set is not None:
            iv = intervals_of(problem.initial_set)
            q = iv.lo.size
            parts.insert(0, StackedRows(iv.C, np.zeros((q, r.U_map.shape[1])), np.zeros(q), iv.lo, iv.hi,
                                        np.zeros(q)))
        X = np.vstack([p.x0_map for p in parts])
        extra = np.einsum("ij,jk,ik->i", X, belief.cov, X)
        std = np.sqrt(np.concatenate([p.std for p in parts]) ** 2 + np.maximum(extra, 0.0))
        rows = StackedRows(X, np.vstack([p.U_map for p in parts]), np.concatenate([p.const for p in parts]),
                           np.concatenate([p.lo for p in parts]), np.concatenate([p.hi for p in parts]), std)
        return dataclasses.replace(pre, key=f"{pre.key}:belief:{belief.key()}", rows=rows, x0_cov=belief.cov,
                                   lead_rows=X.shape[0] - r.lo.size, _derived={})
    # counted with the row covariance it will derive (R x R doubles)
    value, _ = CACHE.get_or_build(("precompute", pre.key, "belief", belief.key()), build,
                                  lambda b: nbytes(b) + 8 * b.rows.lo.size ** 2)
    return value


def cached_precompute(problem: Problem, deadline: float | None = None) -> tuple[Precomputed, bool]:
    """The precomputation for ``problem`` from the worker's cache, else built (by ``deadline``); (value, hit).

    The entry is sized by :func:`worker.engine.support.sizes.precompute_bytes`, which counts the data
    derived from it later (packed kernel arrays, the row covariance).
    """
    return CACHE.get_or_build(("precompute", problem.key()), lambda: precompute(problem, deadline),
                              lambda _: precompute_bytes(problem))


def held_bytes(pre: Precomputed) -> int:
    """The memory ``pre`` takes: its cache entry's size (the estimate, counting derived data), or measured
    when it is not cached (walking its arrays costs ~0.6 ms, a twentieth of a small query)."""
    return CACHE.size_of(("precompute", pre.key)) or nbytes(pre)
