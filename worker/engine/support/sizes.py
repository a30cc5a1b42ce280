"""What a request will ask of a worker, in bytes, estimated before anything large is built.

The service checks these figures against the per-worker memory budget and the
result-size limit and refuses (422 naming the field) what cannot fit; the
engine uses the same formulas to cap what it builds at run time and to size its
cache entries.  Each method registers its estimator in :data:`ESTIMATORS`
(``@estimator("name")``); a new method adds one function here.

Figures are upper estimates of the arrays that are alive at the peak (float64
throughout), not of Python object overhead.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from ..model.problem import Options, Problem
from ..model.sets import intervals_of

__all__ = ["ESTIMATORS", "JSON_NUMBER_BYTES", "Need", "estimator", "hull_facets", "needs", "point_set_bytes",
           "pow2", "precompute_bytes", "reach_result_bytes", "result_bytes", "tube_rows"]

FLOAT = 8
JSON_NUMBER_BYTES = 24
"""A float as JSON text, with its separator (17 significant digits, sign, exponent)."""
_RESULT_FIXED = 600     # bytes of a result's scalar fields as JSON


@dataclass(frozen=True)
class Need:
    """``bytes`` of memory (or of response) that request field ``loc`` asks for; ``what`` says for what."""

    loc: str
    what: str
    bytes: int


Estimator = Callable[[Problem, Options, int], list[Need]]
ESTIMATORS: dict[str, Estimator] = {}


def estimator(method: str) -> Callable[[Estimator], Estimator]:
    """Register ``fn(problem, options, batch) -> [Need, ...]`` as the memory estimate of ``method``."""
    def register(fn: Estimator) -> Estimator:
        ESTIMATORS[method] = fn
        return fn
    return register


def pow2(x: float) -> int:
    """The smallest power of two >= x (at least 1)."""
    p = 1
    while p < x:
        p <<= 1
    return p


def tube_rows(problem: Problem) -> list[int]:
    """Interval rows per step of the tube (what the constraint matrices are sized by)."""
    seen: dict[bytes, int] = {}
    out = []
    for s in problem.tube:
        key = s.key()
        if key not in seen:
            seen[key] = intervals_of(s).C.shape[0]
        out.append(seen[key])
    return out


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
    covariance = R * R + R * N * r if R <= 800 else 0
    return FLOAT * (steps + means + 2 * rows + packed + covariance)


def needs(problem: Problem, method: str, options: Options, batch: int) -> list[Need]:
    """The memory ``method`` asks for, largest first ([] for a method with no estimator)."""
    fn = ESTIMATORS.get(method)
    return sorted(fn(problem, options, batch), key=lambda nd: -nd.bytes) if fn is not None else []


@estimator("chance")
def _chance(problem: Problem, options: Options, batch: int) -> list[Need]:
    return [Need("system", "the per-problem precomputation (grows with n, m and the horizon)",
                 precompute_bytes(problem))]


@estimator("ftbu")
def _ftbu(problem: Problem, options: Options, batch: int) -> list[Need]:
    from ..model.disturbances import Gaussian
    if not isinstance(problem.system.disturbance, Gaussian):
        return _sampled(problem)
    dim = problem.horizon * problem.p
    R = options.randomizations
    opt = pow2(options.optimizer_points)
    gradient = FLOAT * problem.horizon * problem.m * opt * R
    pilot = point_set_bytes(dim, 4 * pow2(options.min_points), R)
    return [*_chance(problem, options, batch),
            Need("options.optimizer_points", "the optimizer's point set and gradients "
                 "(randomizations x optimizer_points x horizon x p)", point_set_bytes(dim, opt, R) + gradient),
            Need("options.min_points", "the certification pilot point set "
                 "(randomizations x 4 min_points x horizon x p)", pilot)]


@estimator("affine")
def _affine(problem: Problem, options: Options, batch: int) -> list[Need]:
    """FTBU's start plus the search's trajectories, the policy and the joint event's stacked rows."""
    from ..methods.affine import CHUNK, VAL_SAMPLES
    N, n, m, p = problem.horizon, problem.n, problem.m, problem.p
    R = sum(tube_rows(problem)) + N * m
    # the lower-triangular K (half of (N m) x (N n)) as L-BFGS-B's variables: its 10 correction pairs and
    # workspace (~25 copies of the variables), plus K, its gradient and the best policy in full
    policy = 16 * (N * m) * (N * n)
    trajectories = 4 * max(VAL_SAMPLES, CHUNK) * N * (n + m + p)
    joint = 3 * R * R + 2 * R * N * (n + p) + (N * n) ** 2 if R <= 800 else 0
    return [*_ftbu(problem, options, batch),
            Need("horizon", "the affine search: feedback matrix (horizon m x horizon n) and simulated "
                 "trajectories", FLOAT * (policy + trajectories)),
            Need("horizon", "the joint event's stacked-row covariance", FLOAT * joint)]


def _sampled(problem: Problem) -> list[Need]:
    """Sampled FTBU: the optimizer's trajectories (draws and row values) and a certification chunk."""
    from ..estimators.sampled import _CHUNK, OPT_SAMPLES
    Q, Np = sum(tube_rows(problem)), problem.horizon * problem.p
    return [Need("system", "sampled trajectories (20,000 x (tube rows + horizon x p)) and the "
                 "precomputation of the Gaussian warm start",
                 FLOAT * (OPT_SAMPLES + _CHUNK) * (2 * Q + Np) + precompute_bytes(problem))]


@estimator("dp")
def _dp(problem: Problem, options: Options, batch: int) -> list[Need]:
    from ..methods.dp import plan
    return [Need("options.grid_spacing", "the DP grids (cells x work arrays) and its input grid",
                 plan(problem, options).nbytes)]


def result_bytes(problem: Problem, method: str, options: Options, batch: int) -> list[Need]:
    """The response's size as JSON: per initial state its input sequence, and the DP value function."""
    per = _RESULT_FIXED + JSON_NUMBER_BYTES * (problem.n + problem.horizon * problem.m)
    out = [Need("x0", "the results (one input sequence of horizon x m numbers per initial state)", batch * per)]
    if method == "affine":
        feedback = JSON_NUMBER_BYTES * problem.horizon ** 2 * problem.m * problem.n
        out.append(Need("horizon", "the policies (a feedback matrix of (horizon m) x (horizon n) numbers per "
                        "initial state)", batch * feedback))
    if method == "dp" and options.return_value_function:
        from ..methods.dp import plan
        counts = plan(problem, options).grid.counts
        cells = counts[0] * (counts[1] if len(counts) > 1 else 1)
        out.append(Need("options.return_value_function", f"the value function on {cells:,} grid points",
                        JSON_NUMBER_BYTES * (cells + sum(counts))))
    return out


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
    vertex = _RESULT_FIXED + JSON_NUMBER_BYTES * (2 * problem.n + problem.horizon * problem.m)
    facets = hull_facets(d, K)
    return [Need("directions", f"{K} vertices with their input sequences", K * vertex),
            Need("directions", f"the hull of {K} vertices in a {d}-dimensional slice: about {facets:,} facets "
                 f"of {problem.n + 1} numbers (fewer directions, or a slice of lower dimension, shrink it)",
                 JSON_NUMBER_BYTES * facets * (problem.n + 1))]
