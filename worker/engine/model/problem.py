"""The problem model: plain dataclasses, no numerics beyond shape checks.

A query is a :class:`Problem` (system, horizon, target tube, input set) plus
one or more initial states and :class:`Options`.  Results are
:class:`QueryResult` (one per x0) inside a :class:`SolveResult`.
Only these plain objects cross a process boundary.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .disturbances import PSD_TOL, Disturbance, Gaussian, as_matrix, disturbance_from_spec
from .errors import InvalidProblem
from .options import Options
from .sets import Box, ConvexSet, Polytope

__all__ = ["Gaussian", "Disturbance", "disturbance_from_spec", "System", "Problem", "Options", "QueryResult",
           "SolveResult", "Timing", "GridInfo", "PSD_TOL", "TimeLimitExceeded"]

class TimeLimitExceeded(Exception):
    """``options.time_limit_s`` passed before a method had any answer to give (DP has no anytime result)."""


@dataclass(frozen=True, eq=False)
class System:
    """``x_{k+1} = A_k x_k + B_k u_k + F_k w_k``.

    ``A``, ``B`` and ``F`` are single matrices (time-invariant) or sequences of
    one matrix per step (time-varying).  ``F=None`` means the identity.
    """

    A: Any
    B: Any
    disturbance: Disturbance
    F: Any = None


@dataclass(frozen=True, eq=False)
class Problem:
    """A terminal-time reach-avoid problem over ``horizon`` steps.

    ``tube[k-1]`` is the set K_k that x_k must lie in (k = 1..N).  The classic
    form is :meth:`reach_avoid` (K_1..K_{N-1} = S, K_N = T, x0 in S).
    ``initial_set``, when given, is the set x0 must lie in (otherwise r = 0).
    After construction ``As``, ``Bs`` and ``Fs`` hold the per-step matrices.
    """

    system: System
    horizon: int
    input_set: ConvexSet
    tube: tuple[ConvexSet, ...]
    initial_set: ConvexSet | None = None
    As: np.ndarray = field(init=False, repr=False)
    Bs: np.ndarray = field(init=False, repr=False)
    Fs: np.ndarray = field(init=False, repr=False)

    @classmethod
    def reach_avoid(cls, system: System, horizon: int, input_set: ConvexSet,
                    safe_set: ConvexSet, target_set: ConvexSet) -> Problem:
        tube = (safe_set,) * (horizon - 1) + (target_set,)
        return cls(system, horizon, input_set, tube, initial_set=safe_set)

    def __post_init__(self) -> None:
        N = int(self.horizon)
        if N < 1:
            raise InvalidProblem("horizon", "must be at least 1")
        As = self._per_step("A", self.system.A, N, None, None)
        n = As.shape[1]
        if As.shape[2] != n:
            raise InvalidProblem("system.A", f"must be square, got {As.shape[1]} x {As.shape[2]}")
        Bs = self._per_step("B", self.system.B, N, n, None)
        p = self.system.disturbance.dim
        if self.system.F is None:
            if p != n:
                raise InvalidProblem("system.F", f"omitted (identity) needs a disturbance of dimension {n}, got {p}")
            Fs = np.broadcast_to(np.eye(n), (N, n, n)).copy()
        else:
            Fs = self._per_step("F", self.system.F, N, n, p)
        if len(self.tube) != N:
            raise InvalidProblem("tube", f"expected {N} sets (one per step), got {len(self.tube)}")
        for k, s in enumerate(self.tube):
            if s.dim != n:
                raise InvalidProblem(f"tube[{k}]", f"expected a set in {n} dimensions, got {s.dim}")
        if self.initial_set is not None and self.initial_set.dim != n:
            raise InvalidProblem("safe_set", f"expected a set in {n} dimensions, got {self.initial_set.dim}")
        if self.input_set.dim != Bs.shape[2]:
            raise InvalidProblem("input_set", f"expected a set in {Bs.shape[2]} dimensions, got {self.input_set.dim}")
        object.__setattr__(self, "horizon", N)
        object.__setattr__(self, "tube", tuple(self.tube))
        object.__setattr__(self, "As", As)
        object.__setattr__(self, "Bs", Bs)
        object.__setattr__(self, "Fs", Fs)

    @staticmethod
    def _per_step(name: str, value: Any, N: int, rows: int | None, cols: int | None) -> np.ndarray:
        a = np.asarray(value, dtype=float)
        if a.ndim == 2:
            a = np.broadcast_to(as_matrix(f"system.{name}", a, (rows, cols)), (N,) + a.shape).copy()
        elif a.ndim == 3:
            if a.shape[0] != N:
                raise InvalidProblem(f"system.{name}", f"a time-varying list needs {N} matrices (the horizon), "
                                 f"got {a.shape[0]}")
            for k in range(N):
                as_matrix(f"system.{name}[{k}]", a[k], (rows, cols))
        else:
            raise InvalidProblem(f"system.{name}", "expected a matrix or a list of matrices")
        return a

    @property
    def n(self) -> int:
        return self.As.shape[1]

    @property
    def m(self) -> int:
        return self.Bs.shape[2]

    @property
    def p(self) -> int:
        return self.Fs.shape[2]

    def key(self) -> str:
        """Content hash of (system, horizon, sets): the precomputation cache key (computed once)."""
        known = self.__dict__.get("_key")
        if known is None:
            known = self._hash()
            object.__setattr__(self, "_key", known)
        return known

    def _hash(self) -> str:
        h = hashlib.sha256()
        for part in (self.As, self.Bs, self.Fs):
            h.update(np.ascontiguousarray(part).tobytes())
        h.update(self.system.disturbance.key())
        h.update(str(self.horizon).encode())
        h.update(self.input_set.key())
        for s in self.tube:
            h.update(s.key())
        h.update(self.initial_set.key() if self.initial_set is not None else b"-")
        return h.hexdigest()[:24]

    def input_feasible(self, U: np.ndarray) -> bool:
        """Whether every row of ``U`` (N x m) lies in the input set, exactly."""
        s = self.input_set
        if isinstance(s, Box):
            return bool(np.all((U >= s.lower) & (U <= s.upper)))
        assert isinstance(s, Polytope)
        return bool(np.all(U @ s.H.T <= s.g))


@dataclass
class QueryResult:
    """The answer for one initial state."""

    x0: list[float]                       # the point, or a belief's mean
    status: str
    lower_bound: float | None = None
    estimate: float | None = None
    std_error: float | None = None
    input_sequence: list[list[float]] | None = None
    bound_source: str | None = None      # "sampled" (RQMC), "boole", "clopper_pearson"(_holdout), "exact"
    chance_bound: float | None = None
    samples: int | None = None
    iterations: int | None = None
    message: str | None = None
    mc_estimate: float | None = None
    mc_std_error: float | None = None
    value: float | None = None            # DP only
    first_input: list[float] | None = None  # DP only
    policy: dict[str, Any] | None = None    # affine only: {"offsets", "feedback", "saturation", "centre"}
    x0_cov: list[list[float]] | None = None  # a belief's covariance (x0 is its mean)
    candidate: int | None = None          # with candidate plans: the index of this one
    solve_s: float = 0.0


@dataclass
class Timing:
    queue_s: float = 0.0
    precompute_s: float = 0.0
    solve_s: float = 0.0
    total_s: float = 0.0


@dataclass(frozen=True)
class GridInfo:
    """The grid a DP solve actually used (returned with its results as ``SolveResult.grid``).

    Per state axis ``lower``, ``upper`` (padded beyond the tube), ``spacing``, ``counts``;
    ``cells``; per input axis ``input_lower``, ``input_upper``, ``input_spacing`` (as used:
    the bounds are grid inputs) and ``input_counts``; ``input_points`` (inside the input set);
    ``disturbance_sigmas``; ``kernel`` ("separable" or "general"); ``memory_mb`` (the estimate
    checked against ``options.memory_mb``).  ``value_function`` (with
    ``options.return_value_function``): ``axes`` and ``values`` of V_0 on the whole grid for
    n <= 2; for n = 3, 4 the 2-D slice over the first two axes through the first x0 (``fixed``
    names the other coordinates and their values).
    """

    lower: list[float]
    upper: list[float]
    spacing: list[float]
    counts: list[int]
    cells: int
    input_lower: list[float]
    input_upper: list[float]
    input_spacing: list[float]
    input_counts: list[int]
    input_points: int
    disturbance_sigmas: float
    kernel: str
    memory_mb: float
    value_function: dict[str, Any] | None = None


@dataclass
class SolveResult:
    method: str
    results: list[QueryResult]
    timing: Timing
    cache_hit: bool
    cache_key: str
    grid: GridInfo | None = None           # DP only: the grid actually used
