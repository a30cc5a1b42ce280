"""What a request will ask of a worker, in bytes, estimated before anything large is built.

The service checks these figures against the per-worker memory budget and the
result-size limit and refuses (422 naming the field) what cannot fit; the
engine uses the same formulas to cap what it builds at run time and to size its
cache entries.  Each method declares its own estimate from these parts
(:mod:`worker.engine.methods`); nothing here knows the methods.

Figures are upper estimates of the arrays that are alive at the peak (float64
throughout), not of Python object overhead.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..model.problem import Problem
from ..model.sets import intervals_of

__all__ = ["FLOAT", "JSON_NUMBER_BYTES", "MAX_ROWS", "RESULT_FIXED_BYTES", "Need", "hull_facets", "point_set_bytes",
           "pow2", "precompute_bytes", "reach_result_bytes", "tube_rows"]

FLOAT = 8
JSON_NUMBER_BYTES = 24
"""A float as JSON text, with its separator (17 significant digits, sign, exponent)."""
RESULT_FIXED_BYTES = 600
"""A result's scalar fields as JSON."""
MAX_ROWS = 800
"""Stacked rows above which the prioritized (dense) estimator is not used: its O(R^3) factorization per plan
costs more than it saves (:mod:`worker.engine.estimators.dense`); no row covariance is built then."""


@dataclass(frozen=True)
class Need:
    """``bytes`` of memory (or of response) that request field ``loc`` asks for; ``what`` says for what."""

    loc: str
    what: str
    bytes: int


def pow2(x: float) -> int:
    """The smallest power of two >= x (at least 1)."""
    p = 1
    while p < x:
        p <<= 1
    return p


def tube_rows(problem: Problem) -> list[int]:
    """Interval rows per step of the tube (what the constraint matrices are sized by); kept on the problem
    (a built problem serves every query of its system: the sets' interval forms cost 20 us a call)."""
    known: tuple[int, ...] | None = problem.__dict__.get("_tube_rows")
    if known is None:
        seen: dict[bytes, int] = {}
        for s in problem.tube:
            key = s.key()
            if key not in seen:
                seen[key] = intervals_of(s).C.shape[0]
        known = tuple(seen[s.key()] for s in problem.tube)
        object.__setattr__(problem, "_tube_rows", known)
    return list(known)


def point_set_bytes(dim: int, per_randomization: int, randomizations: int) -> int:
    """An RQMC point set of ``randomizations`` x ``per_randomization`` points in ``dim`` dimensions
    (the points and their normal quantiles)."""
    return 2 * FLOAT * max(dim, 1) * per_randomization * randomizations


def precompute_bytes(problem: Problem) -> int:
    """The per-problem precomputation with its derived data (packed kernel arrays, row covariance),
    plus the temporaries of building it (the stacked rows twice)."""
    n, m, N, p = problem.n, problem.m, problem.horizon, problem.p
    q = tube_rows(problem)
    R, qmax, r = sum(q), max(q, default=0), p
    steps = sum(n * n + n * m + n + n * r + qk * (n + r + 6) for qk in q)
    means = N * n * (n + N * m + 1)
    rows = R * (n + N * m + 4)
    packed = N * (n * n + n * m + n + n * r + qmax * (n + r + 5) + r + 1)
    covariance = R * R + R * N * r if R <= MAX_ROWS else 0
    return FLOAT * (steps + means + 2 * rows + packed + covariance)


_HULL_K = (64, 256, 1024)
_HULL_FACETS = {4: (350, 1598, 6768), 5: (1094, 6028, 28012), 6: (3511, 24618, 133520),
                7: (10858, 103508, 675380), 8: (32808, 445905, 3514123), 9: (95570, 1298847, 10241000)}
"""Facets of qhull's hull of K directions spread over the unit sphere of a d-dimensional slice (the
reach set's ray ends all at the same distance: the most facets; unequal rays give fewer), measured
for K = 64, 256, 1024 (d = 8 at 1024: random directions, 94 s; d = 9 past 64: d = 8's growth in K)."""


def hull_facets(d: int, K: int) -> int:
    """An estimate of the facets of a reach set's hull (K vertices in a d-dimensional slice), interpolated
    in log K from measured hulls, and at most the upper bound theorem's count (the cyclic polytope's)."""
    import math

    if d <= 1 or K <= d + 1:
        return max(K, 2)
    if d == 2:
        return K
    if d == 3:
        return 2 * K
    table = _HULL_FACETS.get(min(d, 9))
    assert table is not None
    x = math.log(K)
    xs = [math.log(k) for k in _HULL_K]
    ys = [math.log(f) for f in table]
    i = 0 if x <= xs[1] else 1
    y = ys[i] + (ys[i + 1] - ys[i]) * (x - xs[i]) / (xs[i + 1] - xs[i]) if x >= xs[0] else ys[0] + x - xs[0]
    facets = math.exp(y) * 7.0 ** max(d - 9, 0)
    k = d // 2
    ubt = K / (K - k) * math.comb(K - k, k) if d % 2 == 0 else 2 * math.comb(K - k - 1, k)
    return int(min(facets, ubt)) + 1


def reach_result_bytes(problem: Problem, d: int, K: int) -> list[Need]:
    """A reach set's response as JSON: the vertices with their plans, and the hull's rows ``H x <= g``."""
    vertex = RESULT_FIXED_BYTES + JSON_NUMBER_BYTES * (2 * problem.n + problem.horizon * problem.m)
    facets = hull_facets(d, K)
    return [Need("directions", f"{K} vertices with their input sequences", K * vertex),
            Need("directions", f"the hull of {K} vertices in a {d}-dimensional slice: about {facets:,} facets "
                 f"of {problem.n + 1} numbers (fewer directions, or a slice of lower dimension, shrink it)",
                 JSON_NUMBER_BYTES * facets * (problem.n + 1))]
