"""Stochastic reach sets: a certified polytope of initial states that succeed with probability >= theta.

    L(theta) = {x0 in S, E x0 = f : max_U r(x0, U) >= theta}

For a Gaussian disturbance log r(x0, U) is jointly concave in (x0, U), so
L(theta) is convex, and if vertices v_i carry plans U_i with r(v_i, U_i) >=
theta, every point x = sum l_i v_i of their hull succeeds with the blended
plan sum l_i U_i (r(x, U) >= prod r(v_i, U_i)^l_i >= theta).  The
construction:

1. **Slice frame**: x0 = x_p + Z y with Z an orthonormal basis of {E d = 0}
   (all of R^n without a slice); S within the slice is a polytope in y.
2. **Anchor** (:func:`find_anchor`): the initial state of the slice (and of S)
   with the largest certified probability, optimized over (x0, U) jointly: the
   slice coordinates y become extra step-0 inputs of an augmented system
   (x_1 = A x_p + [B, A Z] [u_0; y] + F w_0, zero columns at later steps)
   whose input set also holds "x_p + Z y in S", so the ordinary FTBU (or
   Boole) solver does the joint optimization and its certificate.
3. **Rays** (:func:`shoot`): along each direction d, the largest step t with a
   bound >= theta at anchor + t d, to ``RESOLUTION`` of the ray's length inside
   S (the set is convex: each ray leaves it once), the bracket narrowed by ITP
   (:func:`_largest`: regula falsi kept near the midpoint, never more than one
   trial beyond bisection).  Method ``chance`` searches on Boole's bound (exact:
   no sampling error), each trial's maximization warm-started from the last
   plan.  Method ``ftbu`` first finds that Boole step t_B, then steps out from
   it (steps that at least double, stretched to the secant's estimate of the
   end) with Boole's plan scored by its FTBU estimate on *search* point sets
   (less two standard errors and the margin the final certificate will
   subtract), and finally certifies the chosen point's plan once, on fresh
   point sets, at the per-vertex confidence 1 - (1 - c)/K.  Should that
   certificate fall below theta, the Boole vertex at t_B (exact) is used
   instead, so no ray ends short of chance's.  Rays shot in turn start both
   searches where the previous one ended (``Vertex.hint``, scaled to the new
   ray), and Boole's maximum at the anchor is computed once per worker.
4. **Hull** (:func:`hull`): ``H x <= g`` within ``E x = f`` from qhull in the
   slice coordinates (an interval in one dimension; a hull of lower dimension
   adds equality rows and has volume 0).

With K directions each vertex is certified at 1 - (1 - c)/K, so by the union
bound the whole hull holds at confidence c.  The anchor is not a vertex (it is
certified at c, for information); an empty set is a result, not an error.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import null_space
from scipy.spatial import ConvexHull, QhullError
from scipy.stats import qmc

from .methods.registry import DEFAULT, REGISTRY, check_options, get
from .model.errors import InvalidProblem
from .model.problem import Gaussian, Options, Problem, QueryResult, System
from .model.sets import Polytope
from .optimizers.chance import maximize_boole
from .solvers.ftbu import SIZE_SAFETY, solve_open_loop
from .support import stop
from .support.precompute import cached_precompute

__all__ = ["RESOLUTION", "Frame", "ReachSet", "Vertex", "Anchor", "directions_for", "find_anchor", "frame",
           "coordinate_slice", "hull", "reach_set", "shoot", "vertex_confidence"]

RESOLUTION = 2.0 ** -9     # ray search stops when the bracket is below this fraction of the ray's length in S
MAX_DIRECTIONS = 1024
_RANK_TOL = 1e-9           # relative singular-value cut for slice ranks and degenerate hulls
_SEARCH_POINTS = 256       # points per randomization for the search bounds (the final certificate has its own)
_UNBOUNDED_DOUBLINGS = 40  # a ray leaving no bounded S is doubled this often before being declared unbounded
_FINAL_MIN_S = 0.5         # a vertex found at the deadline still gets this long for its certificate
_ITP_K1, _ITP_SLACK = 0.2, 1   # ITP's truncation constant (times 1 / bracket) and evaluations allowed beyond bisection


@dataclass(frozen=True)
class Frame:
    """The slice ``E x0 = f`` as ``x0 = origin + basis y`` and S within it as ``Hy y <= gy``."""

    origin: np.ndarray      # (n,)
    basis: np.ndarray       # (n, d), orthonormal columns
    E: np.ndarray           # (q, n), q may be 0
    f: np.ndarray           # (q,)
    Hy: np.ndarray          # (r, d)
    gy: np.ndarray          # (r,)

    @property
    def dim(self) -> int:
        return self.basis.shape[1]

    def to_state(self, y: np.ndarray) -> np.ndarray:
        return self.origin + self.basis @ y

    def to_slice(self, x: np.ndarray) -> np.ndarray:
        return (np.asarray(x, float) - self.origin) @ self.basis


@dataclass
class Anchor:
    x0: np.ndarray
    lower_bound: float
    input_sequence: np.ndarray
    bound_source: str | None
    status: str


@dataclass
class Vertex:
    x0: np.ndarray
    direction: np.ndarray
    step: float
    lower_bound: float
    input_sequence: np.ndarray
    bound_source: str | None
    status: str            # "boundary" (the bound falls below theta past it), "safe_set_edge", "unbounded",
                           # "boole_fallback", "time_limit"
    trials: int
    hint: tuple[float, float] | None = None   # (Boole's step / ray length, final step / Boole's step):
                                              # where the next ray's searches start (:func:`shoot`)


@dataclass
class ReachSet:
    """The answer: anchor, vertices, the hull ``H x <= g`` within ``E x = f`` and its volume in the slice."""

    status: str            # "ok", "empty", "time_limit"
    threshold: float
    confidence: float
    method: str
    anchor: Anchor | None
    vertices: list[Vertex]
    directions: int
    H: np.ndarray | None = None
    g: np.ndarray | None = None
    E: np.ndarray | None = None
    f: np.ndarray | None = None
    volume: float = 0.0
    message: str | None = None
    timing: dict[str, float] = field(default_factory=dict)


def vertex_confidence(confidence: float, count: int) -> float:
    """The per-vertex confidence that makes K vertex certificates hold jointly at ``confidence``."""
    return 1.0 - (1.0 - confidence) / max(count, 1)


# --- the slice -------------------------------------------------------------------------------------


def frame(problem: Problem, E: Any = None, f: Any = None) -> Frame:
    """The slice frame; ``InvalidProblem`` naming ``slice.E`` / ``slice.f`` when it is unusable."""
    n = problem.n
    if E is None:
        E_, f_ = np.zeros((0, n)), np.zeros(0)
    else:
        E_ = np.atleast_2d(np.asarray(E, dtype=float))
        f_ = np.asarray(f, dtype=float).reshape(-1)
        if E_.ndim != 2 or E_.shape[1] != n:
            raise InvalidProblem("slice.E", f"expected rows of {n} entries (n)")
        if f_.shape != (E_.shape[0],):
            raise InvalidProblem("slice.f", f"expected {E_.shape[0]} entries (the rows of E)")
        if not (np.isfinite(E_).all() and np.isfinite(f_).all()):
            raise InvalidProblem("slice.E", "entries must be finite")
    if E_.shape[0]:
        origin, *_ = np.linalg.lstsq(E_, f_, rcond=None)
        if not np.allclose(E_ @ origin, f_, rtol=1e-9, atol=1e-9 * (1.0 + np.abs(f_).max())):
            raise InvalidProblem("slice.f", "E x0 = f has no solution")
        basis = null_space(E_, rcond=_RANK_TOL)
    else:
        origin, basis = np.zeros(n), np.eye(n)
    if basis.shape[1] == 0:
        raise InvalidProblem("slice.E", "E x0 = f leaves a single initial state: the slice needs at least "
                             "one free direction")
    S = problem.initial_set
    if S is None:
        Hy, gy = np.zeros((0, basis.shape[1])), np.zeros(0)
    else:
        P = S.as_polytope()
        Hy, gy = P.H @ basis, P.g - P.H @ origin
    return Frame(origin, basis, E_, f_, Hy, gy)


def directions_for(fr: Frame, spec: int | Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    """Unit directions in the slice, shape (K, n): a count spread evenly, or the given vectors (checked).

    In one dimension the two directions +-1; in two, K evenly spaced angles; above, K points of a
    scrambled Halton sequence mapped to the sphere (a low-discrepancy spherical design).
    """
    d = fr.dim
    if isinstance(spec, int | np.integer):
        K = int(spec)
        if d == 1:
            Y = np.array([[1.0], [-1.0]])
        elif K < d + 1 or K > MAX_DIRECTIONS:
            raise InvalidProblem("directions", f"a count between {d + 1} (the slice has dimension {d}) and "
                                 f"{MAX_DIRECTIONS}, got {K}")
        elif d == 2:
            a = 2.0 * np.pi * np.arange(K) / K
            Y = np.column_stack([np.cos(a), np.sin(a)])
        else:
            from scipy.special import ndtri
            u = qmc.Halton(d, scramble=True, seed=0).random(K)
            Y = ndtri(np.clip(u, 1e-12, 1.0 - 1e-12))
            Y /= np.linalg.norm(Y, axis=1, keepdims=True)
        return Y @ fr.basis.T
    D = np.atleast_2d(np.asarray(spec, dtype=float))
    if D.ndim != 2 or D.shape[1] != fr.origin.size:
        raise InvalidProblem("directions", f"expected vectors of {fr.origin.size} entries (n)")
    if D.shape[0] > MAX_DIRECTIONS:
        raise InvalidProblem("directions", f"at most {MAX_DIRECTIONS} vectors, got {D.shape[0]}")
    out = np.empty_like(D)
    for i, v in enumerate(D):
        norm = float(np.linalg.norm(v))
        if not np.isfinite(norm) or norm == 0.0:
            raise InvalidProblem(f"directions[{i}]", "must be a nonzero finite vector")
        if fr.E.shape[0] and np.abs(fr.E @ v).max() > 1e-9 * norm * (1.0 + np.abs(fr.E).max()):
            raise InvalidProblem(f"directions[{i}]", "must lie in the slice (E d = 0)")
        y = fr.to_slice(fr.origin + v)
        out[i] = fr.basis @ (y / np.linalg.norm(y))
    return out


# --- the anchor ------------------------------------------------------------------------------------


def _augmented(problem: Problem, fr: Frame) -> Problem:
    """The system whose step-0 inputs include the slice coordinates y, from the fixed state ``fr.origin``."""
    N, m, d = problem.horizon, problem.m, fr.dim
    Bs = np.zeros((N, problem.n, m + d))
    Bs[:, :, :m] = problem.Bs
    Bs[0, :, m:] = problem.As[0] @ fr.basis
    P = problem.input_set.as_polytope()
    H = np.block([[P.H, np.zeros((P.H.shape[0], d))], [np.zeros((fr.Hy.shape[0], m)), fr.Hy]])
    g = np.concatenate([P.g, fr.gy])
    system = System(problem.As, Bs, problem.system.disturbance, problem.Fs)
    return Problem(system, N, Polytope(H, g, dim_hint=m + d), problem.tube, initial_set=None)


def find_anchor(problem: Problem, fr: Frame, method: str, options: Options) -> Anchor | None:
    """The best initial state of the slice within S and its plan (certified at ``options.confidence``),
    or None when the slice misses S."""
    if fr.Hy.shape[0] and Polytope(fr.Hy, fr.gy).is_empty():
        return None
    aug = _augmented(problem, fr)
    res = solve_open_loop(aug, fr.origin[None, :], dataclasses.replace(options, mc_samples=0),
                          boole_only=get(method).analytic)[0][0]
    Ua = np.asarray(res.input_sequence)
    m = problem.m
    x0 = fr.to_state(Ua[0, m:])
    if problem.initial_set is not None and not bool(problem.initial_set.contains(x0)):
        x0 = _pull_inside(problem, fr, Ua[0, m:])
    return Anchor(x0, float(res.lower_bound or 0.0), Ua[:, :m].copy(), res.bound_source, res.status)


def _pull_inside(problem: Problem, fr: Frame, y: np.ndarray) -> np.ndarray:
    """``y`` moved towards S's Chebyshev centre in the slice until it lies in S (rounding at the edge)."""
    from .optimizers.inputs import interior_point
    centre = interior_point(dataclasses.replace(problem, input_set=Polytope(fr.Hy, fr.gy)))  # type: ignore[arg-type]
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if bool(problem.initial_set.contains(fr.to_state(centre + mid * (y - centre)))):  # type: ignore[union-attr]
            lo = mid
        else:
            hi = mid
    return fr.to_state(centre + lo * (y - centre))


# --- rays ------------------------------------------------------------------------------------------

_EPS = float(np.finfo(float).eps)


def _ray_length(problem: Problem, x: np.ndarray, d: np.ndarray) -> float:
    """The largest t with x + t d in S (inf when S does not bound the ray)."""
    S = problem.initial_set
    if S is None:
        return np.inf
    P = S.as_polytope()
    if P.H.shape[0] == 0:            # no finite side (a box unbounded everywhere)
        return np.inf
    hd = P.H @ d
    slack = P.g - P.H @ x
    up = hd > 1e-14 * (1.0 + np.abs(P.H).max())
    if not up.any():
        return np.inf
    length = float(max(0.0, np.min(slack[up] / hd[up])))
    # the end point as the rays compute it, x + t d, inside S with a margin for the rounding of H y
    # (so a client's own check H y <= g holds exactly, whatever its order of summation)
    for k in range(60):
        y = x + length * d
        if np.all(P.H @ y <= P.g - 8 * _EPS * (np.abs(P.H) @ np.abs(y) + np.abs(P.g))):
            break
        length *= 1.0 - _EPS * 2.0 ** k
    return length


@dataclass
class _Trial:
    """One point of a ray search: its score (passes when >= theta), plan and exact Boole bound."""

    t: float
    score: float
    plan: np.ndarray
    boole: float


def _largest(trial: Callable[[float], _Trial], threshold: float, lo: _Trial, hi: float, tol: float,
             deadline: float, gallop: bool = False, guess: float | None = None) -> tuple[_Trial, int, bool]:
    """The largest t in [lo.t, hi] whose trial scores >= theta, given that ``lo`` does (the set is
    convex: each ray leaves it once).  ``gallop``: first step out from ``lo`` by doubling steps (for
    an end expected near ``lo``).  ``guess`` (a neighbouring ray's answer scaled to this one) is tried
    first: passing, the doubling steps start there; failing, it closes the bracket.  Only the number
    of evaluations depends on it.  Returns ``(trial, evaluations, timed_out)``.

    The bracket is narrowed to ``tol`` by ITP (interpolate, truncate, project; Oliveira and Takahashi
    2020): regula falsi on the scores, kept within a shrinking distance of the midpoint, so it never
    needs more than one evaluation beyond bisection and far fewer on smooth scores (measured on the
    reference sets: 4-6 evaluations per bracket instead of 9-10).
    """
    evaluations = 0
    step = tol
    hi_score = -np.inf
    prev: _Trial | None = None          # the passing trial before ``lo`` (for the slope)
    if guess is not None and lo.t + tol < guess < hi - tol:
        first = trial(guess)
        evaluations += 1
        if first.score >= threshold:
            prev, lo, gallop = lo, first, True
            step = _secant_step(prev, lo, threshold, tol)
        else:
            hi, hi_score, gallop = first.t, first.score, False
    while gallop and lo.t + step < hi:
        if stop.past(deadline):
            return lo, evaluations, True
        out = trial(lo.t + step)
        evaluations += 1
        if out.score < threshold:
            hi, hi_score = out.t, out.score
            break
        prev, lo = lo, out
        step = max(2.0 * step, _secant_step(prev, lo, threshold, tol))
    else:
        if not np.isfinite(hi_score):
            top = trial(hi)
            evaluations += 1
            if top.score >= threshold:
                return top, evaluations, False
            hi_score = top.score
    eps = 0.5 * tol
    n_max = int(np.ceil(np.log2(max((hi - lo.t) / tol, 1.0)))) + _ITP_SLACK
    k1 = _ITP_K1 / max(hi - lo.t, 1e-300)
    j = 0
    while hi - lo.t > tol:
        if stop.past(deadline):
            return lo, evaluations, True
        a, b = lo.t, hi
        fa, fb = lo.score - threshold, hi_score - threshold
        mid = 0.5 * (a + b)
        x_f = (b * fa - a * fb) / (fa - fb) if np.isfinite(fb) and fa > fb else mid
        sigma = np.sign(mid - x_f)
        delta = k1 * (b - a) ** 2
        x_t = x_f + sigma * delta if delta <= abs(mid - x_f) else mid
        r = eps * 2.0 ** (n_max - j) - 0.5 * (b - a)
        t = x_t if abs(x_t - mid) <= r else mid - sigma * r
        t = min(max(t, a + 0.25 * tol), b - 0.25 * tol)
        out = trial(t)
        evaluations += 1
        j += 1
        if out.score >= threshold:
            lo = out
        else:
            hi, hi_score = out.t, out.score
    return lo, evaluations, False


_STARTS: dict[bytes, _Trial] = {}
"""Boole's maximum at recent anchors (every ray starts there: computed once per worker, not per ray)."""


def _start(ray: _Ray, problem: Problem, anchor: Anchor) -> _Trial:
    key = b"".join([problem.key().encode(), anchor.x0.tobytes(), np.asarray(anchor.input_sequence).tobytes(),
                    str(ray.options.max_iterations).encode()])
    if key not in _STARTS:
        if len(_STARTS) >= 8:
            _STARTS.clear()
        _STARTS[key] = ray.boole(0.0)
    start = _STARTS[key]
    if start.boole > 0.0:
        ray.plan = start.plan
    return start


def _secant_step(prev: _Trial, lo: _Trial, threshold: float, tol: float) -> float:
    """A step past ``lo`` a little beyond where the secant through ``prev`` and ``lo`` meets theta
    (scores that fall ever faster put the end before it: one more trial then closes the bracket)."""
    if prev.score <= lo.score:
        return tol
    return max(tol, 1.1 * (lo.score - threshold) * (lo.t - prev.t) / (prev.score - lo.score))


def _seeded(options: Options, purpose: int) -> Options:
    """Options whose point sets are independent of the user's (``purpose`` 1: search, 2: final certificate)."""
    seed = int(np.random.SeedSequence([options.seed, 0x7265616368, purpose]).generate_state(1, np.uint64)[0] >> 1)
    return dataclasses.replace(options, seed=seed, mc_samples=0)


def _evaluate(problem: Problem, x: np.ndarray, options: Options, deadline: float,
              given: np.ndarray | None = None) -> QueryResult:
    """FTBU's answer at one initial state (``given``: certify that plan instead of optimizing)."""
    opts = dataclasses.replace(options, time_limit_s=max(deadline - time.perf_counter(), 1e-3), mc_samples=0)
    return solve_open_loop(problem, x[None, :], opts, given)[0][0]


class _Ray:
    """The trials along one ray ``anchor + t d``: Boole's bound maximized from the last plan, and
    that plan's FTBU estimate on search point sets."""

    def __init__(self, problem: Problem, anchor: Anchor, d: np.ndarray, options: Options, deadline: float) -> None:
        self.problem, self.a, self.d, self.deadline = problem, anchor.x0, d, deadline
        self.pre = cached_precompute(problem)[0]
        self.options = options
        self.search = dataclasses.replace(_seeded(options, 1), max_points=min(options.max_points, _SEARCH_POINTS),
                                          min_points=min(options.min_points, _SEARCH_POINTS))
        self.plan = anchor.input_sequence

    def boole(self, t: float) -> _Trial:
        x = self.a + t * self.d
        out, bound = maximize_boole(self.problem, self.pre, x, self.deadline, self.options.max_iterations,
                                    start=self.plan)
        if bound > 0.0:
            self.plan = out.U
        return _Trial(t, bound, out.U, bound)

    def ftbu(self, t: float) -> _Trial:
        """Boole's plan at t scored by its search estimate less two standard errors and the tolerance
        (about what the final certificate subtracts), or by Boole's exact bound when that is higher."""
        b = self.boole(t)
        res = _evaluate(self.problem, self.a + t * self.d, self.search, self.deadline, b.plan)
        est = (res.estimate or 0.0) - 2.0 * (res.std_error or 0.0) - SIZE_SAFETY * self.options.tolerance
        return _Trial(t, max(b.boole, est), b.plan, b.boole)


def shoot(problem: Problem, anchor: Anchor, direction: np.ndarray, threshold: float, method: str,
          options: Options, count: int, deadline: float, hint: tuple[float, float] | None = None) -> Vertex | None:
    """The vertex on the ray anchor + t d (t >= 0), or None when no point of it keeps a bound >= theta.

    ``hint``: a neighbouring ray's :attr:`Vertex.hint`, where both searches start (warm start)."""
    d = np.asarray(direction, float)
    length = _ray_length(problem, anchor.x0, d)
    ray = _Ray(problem, anchor, d, options, deadline)
    edge = "safe_set_edge"
    if not np.isfinite(length):
        length, edge = _bracket(ray, threshold, method)
    tol = RESOLUTION * max(length, 1e-12)
    start = _start(ray, problem, anchor)
    evaluations, timed_out = 1, False
    best_b: _Trial | None = None
    if start.score >= threshold:
        best_b, n, timed_out = _largest(ray.boole, threshold, start, length, tol, deadline,
                                        guess=None if hint is None else hint[0] * length)
        evaluations += n

    def vertex(tr: _Trial, bound: float, source: str | None, status: str) -> Vertex:
        if status == "boundary":
            status = "time_limit" if timed_out else (edge if tr.t >= length else "boundary")
        t_b = best_b.t if best_b is not None else 0.0
        own = (t_b / length, tr.t / t_b) if t_b > 0.0 and length > 0.0 else None
        return Vertex(anchor.x0 + tr.t * d, d, tr.t, bound, tr.plan, source, status, evaluations, own)

    exact = get(method).analytic
    if best_b is not None and (exact or best_b.t >= length):
        return vertex(best_b, best_b.boole, "boole", "boundary")
    if exact:
        return None
    lo = best_b if best_b is not None else _Trial(0.0, threshold, anchor.input_sequence, 0.0)
    ray.plan = lo.plan
    guess = None if hint is None or best_b is None else hint[1] * best_b.t
    best, n, timed_out = _largest(ray.ftbu, threshold, lo, length, tol, deadline, gallop=best_b is not None,
                                  guess=guess)
    evaluations += n
    plan = best.plan
    final_opts = dataclasses.replace(_seeded(options, 2), confidence=vertex_confidence(options.confidence, count))
    final = _evaluate(problem, anchor.x0 + best.t * d, final_opts,
                      max(deadline, time.perf_counter() + _FINAL_MIN_S), plan)
    evaluations += 1
    if (final.lower_bound or 0.0) >= threshold:
        return vertex(_Trial(best.t, 0.0, plan, 0.0), float(final.lower_bound or 0.0), final.bound_source,
                      "boundary")
    if best_b is None:
        return None
    return vertex(best_b, best_b.boole, "boole", "boole_fallback")


def _bracket(ray: _Ray, threshold: float, method: str) -> tuple[float, str]:
    """For a ray S does not bound: the first doubled step whose trial fails (status "boundary"), else
    the last one tried (status "unbounded": the set may go on)."""
    t = 1.0 + float(np.abs(ray.a).max())
    for _ in range(_UNBOUNDED_DOUBLINGS):
        if stop.past(ray.deadline):
            break
        if (ray.boole(t) if get(method).analytic else ray.ftbu(t)).score < threshold:
            return t, "boundary"
        t *= 2.0
    return t, "unbounded"


# --- the hull --------------------------------------------------------------------------------------


def hull(fr: Frame, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(H, g, volume)``: the convex hull of ``points`` (K x n, in the slice) as H x <= g, within E x = f.

    Computed by qhull in the slice coordinates; a hull of lower dimension than the slice (or
    in one dimension) is described in its own affine hull plus equality rows, with volume 0.
    """
    Y = np.atleast_2d(fr.to_slice(points))
    d = fr.dim
    centre = Y.mean(axis=0)
    _, s, Vt = np.linalg.svd(Y - centre, full_matrices=True)
    scale = max(1.0, float(np.abs(Y).max()))
    rank = int(np.sum(s > _RANK_TOL * scale))
    V, W = Vt[:rank].T, Vt[rank:].T          # within the points' affine hull / across it
    Z = (Y - centre) @ V
    if rank == 0:
        Hz, gz, vol = np.zeros((0, 0)), np.zeros(0), 0.0
    elif rank == 1:
        Hz, gz = np.array([[1.0], [-1.0]]), np.array([Z.max(), -Z.min()])
        vol = float(Z.max() - Z.min())
    else:
        try:
            h = ConvexHull(Z)
        except QhullError:                     # nearly degenerate after all: joggle
            h = ConvexHull(Z, qhull_options="QJ")
        Hz, gz, vol = h.equations[:, :-1], -h.equations[:, -1], float(h.volume)
    # rows in y: Hz V^T (y - c) <= gz ; across the affine hull W^T (y - c) = 0 as two inequalities
    Hy = np.vstack([Hz @ V.T, W.T, -W.T]) if rank < d else Hz @ V.T
    gy = np.concatenate([gz + Hz @ V.T @ centre, *([W.T @ centre, -W.T @ centre] if rank < d else [])])
    if rank < d:
        vol = 0.0
    # back to the state: y = B^T (x - o), so Hy y <= gy  <=>  (Hy B^T) x <= gy + Hy B^T o
    H = Hy @ fr.basis.T
    g = gy + H @ fr.origin
    return H, g, vol


# --- the whole construction ------------------------------------------------------------------------

RayMap = Callable[[Callable[[int], Vertex | None], Iterable[int]], Iterable[Vertex | None]]


def reach_set(problem: Problem, threshold: float, E: Any = None, f: Any = None,
              directions: int | Sequence[Sequence[float]] = 20, method: str = DEFAULT,
              options: Options | None = None, ray_map: RayMap = map,
              progress: Callable[[float], None] | None = None) -> ReachSet:
    """Anchor, K rays (through ``ray_map``, e.g. an executor's ``map``), hull.  See the module docstring."""
    options = options or Options()
    check(problem, threshold, method, options)
    t0 = time.perf_counter()
    deadline = t0 + options.time_limit_s
    fr = frame(problem, E, f)
    D = directions_for(fr, directions)
    anchor = find_anchor(problem, fr, method, options)
    t_anchor = time.perf_counter() - t0
    if anchor is None or anchor.lower_bound < threshold:
        return empty(problem, fr, threshold, method, options, anchor, len(D), {"anchor_s": t_anchor})
    done = [0]
    last: list[tuple[float, float] | None] = [None]     # the previous ray's hint (in turn: its neighbour)

    def ray(i: int) -> Vertex | None:
        if stop.past(deadline):       # out of time: no vertex on this ray
            return None
        v = shoot(problem, anchor, D[i], threshold, method, options, len(D), deadline, last[0])
        if v is not None and v.hint is not None:
            last[0] = v.hint
        done[0] += 1
        if progress is not None:
            progress(done[0] / len(D))
        return v

    vertices = [v for v in ray_map(ray, range(len(D))) if v is not None]
    t_rays = time.perf_counter() - t0 - t_anchor
    return assemble(fr, threshold, method, options, anchor, vertices, len(D),
                    {"anchor_s": t_anchor, "rays_s": t_rays}, time.perf_counter() > deadline)


def check(problem: Problem, threshold: float, method: str, options: Options) -> None:
    """What the construction needs: a Gaussian disturbance, a threshold in (0, 1), a method that builds
    reach sets, and only the options that such a reach set reads (:class:`InvalidProblem` otherwise)."""
    if not isinstance(problem.system.disturbance, Gaussian):
        raise InvalidProblem("system.disturbance", "reach sets need a Gaussian disturbance (the hull is "
                             "certified through the joint log-concavity of the probability)")
    if not 0.0 < threshold < 1.0:
        raise InvalidProblem("threshold", f"must lie strictly between 0 and 1, got {threshold!r}")
    reads = get(method).reach_options
    if reads is None:
        builders = [m.name for m in REGISTRY.values() if m.reach_options is not None]
        raise InvalidProblem("method", f"reach sets are built with {' or '.join(builders)}, not {method}")
    check_options(options, reads, f"a reach set with method {method!r}")


def empty(problem: Problem, fr: Frame, threshold: float, method: str, options: Options, anchor: Anchor | None,
          count: int, timing: dict[str, float]) -> ReachSet:
    """The empty answer: the slice misses S, or even the anchor's bound is below theta."""
    if anchor is None:
        msg = "the slice E x0 = f does not meet the safe set: no initial state qualifies"
    else:
        msg = (f"no initial state of the slice reaches the threshold: the best certified bound "
               f"(at the anchor) is {_below(anchor.lower_bound, threshold)} < {threshold!r}")
    return ReachSet("empty", threshold, options.confidence, method, anchor, [], count, E=fr.E, f=fr.f,
                    message=msg, timing=timing)


def _below(bound: float, threshold: float) -> str:
    """``bound`` with the fewest digits (at least 4) that still tell it from ``threshold``."""
    for digits in range(4, 18):
        if f"{bound:.{digits}g}" != f"{threshold:.{digits}g}":
            return f"{bound:.{digits}g}"
    return repr(bound)


def assemble(fr: Frame, threshold: float, method: str, options: Options, anchor: Anchor,
             vertices: list[Vertex], count: int, timing: dict[str, float], timed_out: bool) -> ReachSet:
    """The hull of the vertices found, with the status of the whole construction."""
    timed_out = timed_out or any(v.status == "time_limit" for v in vertices)
    status = "time_limit" if timed_out else "ok"
    if not vertices:
        return ReachSet("time_limit" if timed_out else "empty", threshold, options.confidence, method, anchor, [],
                        count, E=fr.E, f=fr.f, message="no ray produced a certified vertex", timing=timing)
    t = time.perf_counter()
    H, g, vol = hull(fr, np.array([v.x0 for v in vertices]))
    timing = {**timing, "hull_s": time.perf_counter() - t}
    msg = None
    if len(vertices) < count:
        msg = f"{count - len(vertices)} of {count} rays gave no certified vertex; the hull of the others is returned"
    return ReachSet(status, threshold, options.confidence, method, anchor, vertices, count, H, g, fr.E, fr.f, vol,
                    msg, timing)


def coordinate_slice(n: int, fixed: dict[int, float]) -> tuple[np.ndarray, np.ndarray]:
    """``(E, f)`` fixing the coordinates ``fixed`` (index -> value), e.g. ``{2: 0.0, 3: 0.0}`` for vx = vy = 0."""
    idx = sorted(fixed)
    E = np.eye(n)[idx]
    return E, np.array([fixed[i] for i in idx], dtype=float)

