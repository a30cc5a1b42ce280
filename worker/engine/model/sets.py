"""Convex sets: axis-aligned boxes and H-polytopes.

Every set can be turned into *interval constraints* ``lo <= C x <= hi`` with
parallel rows of an H-polytope merged into one two-sided row.  The Gaussian
estimator works on these: a box in n dimensions becomes n rows instead of 2n,
which halves the integration dimension bookkeeping and keeps the per-step LQ
factor square.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidProblem

__all__ = ["Box", "Polytope", "ConvexSet", "Intervals", "intervals_of", "stack_intervals"]

_PARALLEL_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Box:
    """The box ``lower <= x <= upper`` (entries may be +-inf for a slab)."""

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower, dtype=float).reshape(-1)
        hi = np.asarray(self.upper, dtype=float).reshape(-1)
        if lo.shape != hi.shape:
            raise InvalidProblem("upper", "must have as many entries as lower")
        if np.isnan(lo).any() or np.isnan(hi).any():
            raise InvalidProblem("lower" if np.isnan(lo).any() else "upper", "bounds must not be NaN")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return self.lower.size

    def is_empty(self) -> bool:
        return bool(np.any(self.lower > self.upper))

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Membership of the points ``x`` (shape (..., n))."""
        x = np.asarray(x, dtype=float)
        return np.all((x >= self.lower) & (x <= self.upper), axis=-1)

    def bounding_box(self) -> Box:
        return self

    def as_polytope(self) -> Polytope:
        n = self.dim
        H = np.vstack([np.eye(n), -np.eye(n)])
        g = np.concatenate([self.upper, -self.lower])
        keep = np.isfinite(g)
        return Polytope(H[keep], g[keep], dim_hint=n)

    def key(self) -> bytes:
        return b"box" + self.lower.tobytes() + self.upper.tobytes()


@dataclass(frozen=True, eq=False)
class Polytope:
    """The H-polytope ``H x <= g`` (possibly unbounded, e.g. a slab).

    Each row is scaled by a power of two (exactly: the set is unchanged) so that its largest entry
    is in [1, 2): a row given as ``[1e300, 0] x <= 1e300`` is ``|x1| <= 1`` to the emptiness LP,
    the bounding box and every check after them, not a row of numbers near overflow.
    """

    H: np.ndarray
    g: np.ndarray
    dim_hint: int | None = None

    def __post_init__(self) -> None:
        H = np.asarray(self.H, dtype=float)
        g = np.asarray(self.g, dtype=float).reshape(-1)
        if H.ndim == 1 and H.size == 0 and self.dim_hint is not None:
            H = H.reshape(0, self.dim_hint)
        if H.ndim != 2 or H.shape[0] != g.size:
            raise InvalidProblem("H", "H must be a q x n matrix and g a vector of length q")
        if not (np.isfinite(H).all() and not np.isnan(g).any()):
            raise InvalidProblem("H" if not np.isfinite(H).all() else "g", "H must be finite and g not NaN")
        if H.size:
            _, exp = np.frexp(np.max(np.abs(H), axis=1))       # largest entry m 2^exp, m in [0.5, 1)
            shift = np.where(exp != 0, 1 - exp, 0)              # to [1, 2): unit rows (boxes) stay as given
            H, g = np.ldexp(H, shift[:, None]), np.ldexp(g, shift)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "g", g)

    @property
    def dim(self) -> int:
        return self.H.shape[1]

    def contains(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return np.all(x @ self.H.T <= self.g + 1e-12 * (1.0 + np.abs(self.g)), axis=-1)

    def is_empty(self) -> bool:
        """Feasibility by a linear program (an empty polytope is an error upstream)."""
        if self.H.shape[0] == 0:
            return False
        if np.any(self.g == -np.inf):
            return True
        from scipy.optimize import linprog  # here, not at the top: the model stays importable without scipy
        rows = np.isfinite(self.g)
        res = linprog(np.zeros(self.dim), A_ub=self.H[rows], b_ub=self.g[rows],
                      bounds=[(None, None)] * self.dim, method="highs")
        return res.status == 2

    def bounding_box(self) -> Box:
        """The tightest enclosing box (infinite sides where unbounded), by 2n LPs."""
        from scipy.optimize import linprog
        n = self.dim
        lo = np.full(n, -np.inf)
        hi = np.full(n, np.inf)
        rows = np.isfinite(self.g)
        for i in range(n):
            for sign, out in ((1.0, lo), (-1.0, hi)):
                c = np.zeros(n)
                c[i] = sign
                res = linprog(c, A_ub=self.H[rows], b_ub=self.g[rows],
                              bounds=[(None, None)] * n, method="highs")
                if res.status == 0:
                    out[i] = sign * res.fun
        return Box(lo, hi)

    def as_polytope(self) -> Polytope:
        return self

    def key(self) -> bytes:
        return b"poly" + np.ascontiguousarray(self.H).tobytes() + self.g.tobytes()


ConvexSet = Box | Polytope


@dataclass(frozen=True, eq=False)
class Intervals:
    """Constraints ``lo <= C x <= hi`` with unit-norm rows ``C`` (infinite sides allowed)."""

    C: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    def contains(self, x: np.ndarray) -> np.ndarray:
        v = np.asarray(x, dtype=float) @ self.C.T
        return np.all((v >= self.lo) & (v <= self.hi), axis=-1)


def intervals_of(s: ConvexSet) -> Intervals:
    """Merge parallel rows of ``s`` into two-sided interval constraints."""
    if isinstance(s, Box):
        keep = np.isfinite(s.lower) | np.isfinite(s.upper)
        return Intervals(np.eye(s.dim)[keep], s.lower[keep].copy(), s.upper[keep].copy())
    H, g = s.H, s.g
    rows: list[np.ndarray] = []
    lo: list[float] = []
    hi: list[float] = []
    for h, b in zip(H, g, strict=True):
        norm = float(np.linalg.norm(h))
        if norm == 0.0:
            if b < 0:  # 0 <= b fails: the set is empty; encode as an impossible row
                rows.append(np.zeros(s.dim))
                lo.append(np.inf)
                hi.append(-np.inf)
            continue
        if b == np.inf:
            continue
        h = h / norm
        b = b / norm
        for i, c in enumerate(rows):
            dot = float(c @ h)
            if abs(dot - 1.0) < _PARALLEL_TOL:
                hi[i] = min(hi[i], b)
                break
            if abs(dot + 1.0) < _PARALLEL_TOL:
                lo[i] = max(lo[i], -b)
                break
        else:
            rows.append(h)
            lo.append(-np.inf)
            hi.append(b)
    C = np.array(rows).reshape(len(rows), s.dim)
    return Intervals(C, np.array(lo, dtype=float), np.array(hi, dtype=float))


def stack_intervals(parts: list[Intervals]) -> Intervals:
    """Concatenate interval constraints over the same space."""
    return Intervals(np.vstack([p.C for p in parts]),
                     np.concatenate([p.lo for p in parts]),
                     np.concatenate([p.hi for p in parts]))
