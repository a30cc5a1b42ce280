"""FTBU for Gaussian disturbances: optimize on common random numbers, certify on fresh ones.

Per initial state:

1. x0 outside the safe set: r = 0 for every plan (status ``infeasible``).
2. Boole's bound and its maximizer U_c (method ``chance`` stops here).
3. Maximize log r(x0, U) on a fixed RQMC point set (smooth, log-concave, exact
   gradients), warm-started at U_c; skipped when Boole's bound is already
   within the tolerance of 1.  When Boole's bound is 0 (its maximizer then says
   little) the plan with the largest smallest normalized margin (an LP) is a
   second start, and the better of the two by the fixed-sample objective wins.
   The surrogate is the prioritized recursion of :mod:`worker.engine.estimators.dense` in
   the ordering chosen at the start, else the time-ordered one.  The optimizer
   stops when the Frank-Wolfe gap (for a concave objective, a bound on what is
   left to gain) can no longer move the probability by a tenth of the tolerance.
4. Certify the final U on independent point sets (prioritized estimator where
   it applies): pilots size the final set, the final set alone gives
   ``estimate``, ``std_error`` and ``lower_bound = max(0, estimate - t_{R-1,
   conf} * std_error - estimate * s - rounding)`` with s ~ ln(1/(1-conf)) / samples
   the share of the estimate that a region none of the points visited can hide
   (:func:`unseen_share`).  Boole's bound is exact, so the larger of
   the two certificates (and of Boole's bound at U_c with U_c returned) is
   still a valid bound at the same confidence.
"""

from __future__ import annotations

import bisect
import functools
import math
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..estimators.dense import MAX_ROWS, prioritized, weights
from ..estimators.gaussian import DRAW_COST, Draws, Estimate, PointSet, genz, point_set, t_quantile
from ..model.belief import Belief, InitialState, mean_of
from ..model.disturbances import Gaussian
from ..model.errors import InvalidProblem
from ..model.problem import Options, Problem, QueryResult, TimeLimitExceeded
from ..model.sets import Box
from ..optimizers.box import LOG_MEAN_WEIGHT, AffineRows, ascend, evaluate, limits
from ..optimizers.chance import boole_bound, max_margin_plan, maximize_boole
from ..optimizers.inputs import interior_point, make_feasible, maximize
from ..support import stop
from ..support.batch import Plans, given_plan, run_batch
from ..support.cache import CACHE
from ..support.precompute import Precomputed, cached_precompute, held_bytes, with_belief
from ..support.sizes import point_set_bytes, pow2

__all__ = ["ROUNDING", "SIZE_SAFETY", "Integrand", "Points", "certify", "certify_estimator", "estimate_points",
           "integrand", "solve_open_loop", "unseen_share"]

_OPT_STREAM, _PILOT_STREAM, _PILOT2_STREAM, _FINAL_STREAM, _REPORT_STREAM = 0, 1, 2, 3, 4
_CERTIFY_SHARE = 0.3   # of each query's time budget kept for certification
_MAX_RATE = 0.75       # assumed QMC error decay M^-rate is clamped to [0.5, this]: pilot rates are noisy
SIZE_SAFETY = 0.8     # size the final set for a margin of 0.8 * tolerance
_MEASURE_RATE_ABOVE = 8   # a second pilot (4x the first) pays off only for finals above 8x the first
ROUNDING = 4.0 * np.finfo(float).eps   # per truncated-normal factor of a weight
_DENSE_POINTS_DIVISOR = 4   # the prioritized surrogate needs fewer optimizer points (measured: ~50x lower variance)
_NEGLIGIBLE = 0.1      # stop optimizing when what is left to gain moves p by less than this times the tolerance
_BLOCK = 256           # points per randomization summed on their own: an estimate never depends on how it was split
_PIECE_S = 0.02        # seconds of weights between two looks at the task's stop
_KEEP_BYTES = 256 * 2**20   # larger final sets (or larger than the memory budget left) are drawn piece by piece
_OVERRUN_S = 0.25      # seconds a final set may run past the query's deadline (the time a point takes is noisy)


class Points:
    """Point sets by (stream, power of two), drawn once per process and shared by every query.

    A set of M points per randomization is the first M points of every randomization of the
    stream's set for the power of two at or above M (interleaved: a prefix, no copy), so the sizes
    between two powers of two cost one draw.  Streams keep the optimizer's points independent of
    the certification points; reusing a stream across queries is harmless (each bound is valid on
    its own).  They live in the worker's byte-bounded cache (:mod:`worker.engine.support.cache`).
    """

    def __init__(self, options: Options) -> None:
        self.options = options

    def _key(self, dim: int, stream: int, per_randomization: int) -> tuple[Any, ...]:
        o = self.options
        return ("points", dim, o.seed, o.randomizations, stream, pow2(per_randomization))

    def _seed(self, stream: int, per_randomization: int) -> np.random.SeedSequence:
        return np.random.SeedSequence([self.options.seed, stream, pow2(per_randomization)])

    def get(self, dim: int, stream: int, per_randomization: int) -> PointSet:
        ps = self.cached(dim, stream, per_randomization)
        if ps is None:
            full = pow2(per_randomization)
            ps = point_set(dim, full, self.options.randomizations, self._seed(stream, full))
            CACHE.put(self._key(dim, stream, full), ps, ps.nbytes)
        return ps.prefix(per_randomization)

    def cached(self, dim: int, stream: int, per_randomization: int) -> PointSet | None:
        """The set :meth:`get` would return, if it is drawn already."""
        ps: PointSet | None = CACHE.get(self._key(dim, stream, per_randomization))
        return ps.prefix(per_randomization) if ps is not None and ps.per_randomization >= per_randomization else None

    def keep(self, dim: int, stream: int, ps: PointSet) -> None:
        """Keep a set drawn piece by piece (:meth:`draws`, with normals; maybe shorter than its power of
        two) for :meth:`get`."""
        CACHE.put(self._key(dim, stream, ps.per_randomization), ps, ps.nbytes)

    def draws(self, dim: int, stream: int, per_randomization: int, normals: bool) -> Draws:
        """The points of :meth:`get` with the same arguments, drawn piece by piece."""
        return Draws(dim, per_randomization, self.options.randomizations, self._seed(stream, per_randomization),
                     normals)


@dataclass(frozen=True)
class Integrand:
    """One plan's weights on the unit cube of ``dims`` dimensions: ``weigh(points, normals)`` (the points'
    normal quantiles, None unless ``normals``), each weight a product of ``factors`` truncated-normal
    masses (for the rounding allowance).  Their mean over uniform points is the probability."""

    dims: int
    factors: int
    weigh: Callable[[np.ndarray, np.ndarray | None], np.ndarray]
    normals: bool = True


def integrand(pre: Precomputed, x0: np.ndarray, U: np.ndarray) -> Integrand:
    """The plan's integrand: the prioritized one (far lower variance) when the stacked rows allow it,
    else the time-ordered recursion (which draws its own normals)."""
    factor = prioritized(pre, x0, U)
    if factor is None:
        return Integrand(pre.dim, pre.dim, lambda pts, _: genz(pre, x0, U, pts)[0], normals=False)
    return Integrand(factor.dims, factor.rows, lambda pts, nrm: weights(factor, pts, nrm))


def _block_sums(w: np.ndarray, out: np.ndarray, first: int) -> None:
    """Sums of ``w`` (k rows of points from a block boundary on) per block of ``_BLOCK`` points, into
    ``out[:, first:]`` (k rows)."""
    full = w.shape[1] // _BLOCK
    if full:
        out[:, first:first + full] = w[:, :full * _BLOCK].reshape(w.shape[0], full, _BLOCK).sum(axis=2)
    if w.shape[1] > full * _BLOCK:
        out[:, first + full] = w[:, full * _BLOCK:].sum(axis=1)


def estimate_points(f: Integrand, points: Points, stream: int, size: int, per_point: float = 0.0,
                    deadline: float | None = None, keep: bool = True) -> Estimate | None:
    """The RQMC estimate of ``f`` on ``size`` points per randomization of ``stream``.

    Computed in pieces of about ``_PIECE_S`` seconds, each the next blocks of every randomization
    (``per_point``: the predicted seconds a point's weight takes; a set predicted quicker than that is
    one call), the task's stop looked at before each piece: a cancel raises
    :class:`~worker.engine.support.stop.Cancelled`; past ``deadline`` (or the task's own), the
    estimate of the points finished in every randomization (the first m of each, m a multiple of
    ``_BLOCK``), or None when not one block is; with no ``deadline``,
    :func:`~.stop.stopped` is raised instead.  The weights are summed per block of ``_BLOCK`` points
    and the block sums added in one fixed order, so an estimate depends on ``size`` and the points
    counted alone, never on the pieces.  A set not in the point cache is drawn piece by piece too,
    and then kept there (``keep``) or not.
    """
    R = points.options.randomizations
    blocks = -(-size // _BLOCK)
    sums = np.zeros((R, blocks))
    ps = points.cached(f.dims, stream, size)
    drawing = per_point + (0.0 if ps is not None else DRAW_COST.per_point(f.dims, keep or f.normals))
    if size * R * drawing <= _PIECE_S:          # the small sets of quick queries: one call
        ps = ps if ps is not None else points.get(f.dims, stream, size) if keep else None
        if ps is not None:
            w = f.weigh(ps.points, ps.normals if f.normals else None)
            _block_sums(w.reshape(size, R).T, sums, 0)
            return _estimate(sums, size)
    draws = None if ps is not None else points.draws(f.dims, stream, size, keep or f.normals)
    kept = np.empty((2, R * size, max(f.dims, 1))) if draws is not None and keep else None   # points, normals
    step = max(1, int(_PIECE_S / (max(drawing, 1e-9) * R * _BLOCK)))     # blocks of every randomization per piece
    done = 0
    while done < blocks:
        if stop.past(math.inf if deadline is None else deadline):
            if deadline is None or stop.cancelled():
                raise stop.stopped(f"the estimate on {R} x {size} points was stopped")
            return _estimate(sums, done * _BLOCK) if done else None
        end = min(blocks, done + step)
        lo, hi = done * _BLOCK, min(size, end * _BLOCK)
        rows = slice(lo * R, hi * R)             # the points lo..hi of every randomization (interleaved)
        t0 = time.perf_counter()
        normals: np.ndarray | None
        if ps is not None:
            piece, normals = ps.points[rows], ps.normals[rows]
        else:
            assert draws is not None
            piece, normals = draws.next(hi - lo)
            if kept is not None:
                kept[0, rows], kept[1, rows] = piece, normals
        _block_sums(f.weigh(piece, normals if f.normals else None).reshape(hi - lo, R).T, sums, done)
        done = end
        measured = (time.perf_counter() - t0) / (R * (hi - lo))        # seconds a point, drawing included
        step = max(1, int(_PIECE_S / (max(measured, 1e-9) * R * _BLOCK)))
    if kept is not None:
        points.keep(f.dims, stream, PointSet(kept[0], R, kept[1]))
    return _estimate(sums, size)


def keeps(f: Integrand, size: int, options: Options, reserved_bytes: int) -> bool:
    """Whether ``size`` points per randomization of ``f`` are drawn through the point cache (which draws
    the power of two at or above it): not a set the memory budget left (``reserved_bytes`` are taken)
    cannot hold, nor one too large to be worth keeping (those are drawn piece by piece: the same
    points, not kept)."""
    room = options.memory_mb * 2**20 - reserved_bytes
    return point_set_bytes(f.dims, pow2(size), options.randomizations) <= min(_KEEP_BYTES, room)


def _estimate(sums: np.ndarray, counted: int) -> Estimate:
    """The estimate and its standard error over the randomizations from the block sums of their first
    ``counted`` points."""
    R = sums.shape[0]
    means = sums[:, :-(-counted // _BLOCK)].sum(axis=1) / counted
    return Estimate(float(means.mean()), float(means.std(ddof=1) / np.sqrt(R)), R * counted)


def certify(pre: Precomputed, x0: np.ndarray, U: np.ndarray, options: Options, points: Points,
            deadline: float, floor: float = 0.0) -> tuple[Estimate, float, str | None, float]:
    """Certified (estimate, lower bound, limit, seconds a point) for the plan ``U`` on fresh point sets.

    Pilot sets size the final set; the final set alone gives the bound, so the
    sizing never biases it.  The final set is the smallest whose predicted margin
    (t times the standard error plus :func:`unseen_share`) meets 0.8 times the
    tolerance, within ``max_points`` and the time left.  A small
    pilot (m points per randomization) predicts the standard error at the slowest
    plausible rate (1/sqrt(M)); when that asks for
    more than 8m, a second pilot of 4m first measures how fast the standard
    error really falls (QMC beats 1/sqrt(M) by an integrand-dependent
    amount; the measured rate is clamped).  When the pilots show that no sample
    size can beat ``floor`` (an exact bound already in hand) by the tolerance,
    the pilot is returned with a sampled bound of 0 and the caller keeps ``floor``.
    ``limit`` says what kept the final set below the size the tolerance asks for:
    ``"time_limit"`` (also when the final set was stopped before its end) or ``"max_points"``, or None.
    """
    return certify_estimator(integrand(pre, x0, U), points, options, deadline, held_bytes(pre), floor)


def unseen_share(confidence: float, samples: int) -> float:
    """``ln(1 / (1 - confidence)) / samples``: the share of the estimate that no spread of the samples can show.

    Every point is uniform on the unit cube.  A region of measure v is missed by all
    N points with probability at least 1 - N v, and then no statistic of the points
    sees it (so no N-point certificate, of any kind, can have a margin much below
    ~1/N for every integrand).  For independent points a region of measure
    v >= ln(1/alpha) / N is missed with probability (1 - v)^N <= alpha; a missed
    region smaller than that leaves the estimate at about the mean weight w over the
    rest of the cube, while the probability is at least (1 - v) w (the weights are
    >= 0): the estimate overstates it by at most the share v of itself.  So the bound
    subtracts ``estimate * unseen_share`` on top of the t
    margin, which covers what the points did see.  (Measured: without it 27 of 30
    bounds of a 100-row query with std_error ~1e-9 lay above the exact truth at
    confidence 0.9; docs/certificates.md.)
    """
    return min(1.0, float(-np.log1p(-confidence) / samples))


@functools.cache
def _ladder(m0: int, cap: int) -> tuple[int, ...]:
    """Final set sizes per randomization, ascending from ``m0`` to ``cap`` (powers of two) in eighth
    steps between powers of two: a set is at most 1.125x the smallest that meets the target, not 2x."""
    sizes = {cap}
    M = m0
    while M < cap:
        sizes.update(M * (8 + j) // 8 for j in range(8))
        M *= 2
    return tuple(sorted(sizes))


def _largest(ladder: Sequence[int], room: float) -> int:
    """The largest size on the ladder at most ``room``, never below its first (the small pilot's size,
    since the t margin assumes roughly normal means)."""
    return ladder[max(bisect.bisect_right(ladder, room) - 1, 0)]


def _margin(pilot: Estimate, m_pilot: int, rate: float, tq: float, options: Options, M: int) -> float:
    """The margin predicted for M points per randomization: t * se * (m_pilot / M)^rate plus the unseen share."""
    value = min(max(pilot.value, 0.0), 1.0)
    return tq * pilot.std_error * (m_pilot / M) ** rate + value * unseen_share(options.confidence,
                                                                                M * options.randomizations)


def _final_size(pilot: Estimate, m_pilot: int, rate: float, tq: float, options: Options, target: float,
                ladder: Sequence[int]) -> int:
    """The smallest size on the ladder whose predicted margin meets ``target`` (else the largest); the
    margin falls as the size grows, so a bisection finds it."""
    i = bisect.bisect_left(ladder, True, key=lambda M: _margin(pilot, m_pilot, rate, tq, options, M) <= target)
    return ladder[min(i, len(ladder) - 1)]


def certify_estimator(f: Integrand, points: Points, options: Options, deadline: float, reserved_bytes: int,
                      floor: float = 0.0) -> tuple[Estimate, float, str | None, float]:
    """:func:`certify` for any :class:`Integrand` (the affine policies' joint event uses it too) on
    ``points``; ``reserved_bytes`` of the memory budget are taken already (the precomputation).

    The bound is ``estimate * (1 - unseen_share(conf, samples)) - t_{R-1, conf} * std_error - rounding``.
    The final set is computed in pieces (:func:`estimate_points`): a cancel stops it at once, and
    one running past the deadline (the time a point takes was mispredicted, the machine got busy)
    is stopped there; its bound then comes from the points finished in every randomization (an
    independent set of R randomizations of fewer points; docs/certificates.md), or, with not one
    block finished, is 0 (the caller keeps its exact bound).  A set too large to keep in the
    memory budget is drawn piece by piece instead of capped.
    """
    tq = t_quantile(options.confidence, options.randomizations)
    R = options.randomizations
    m0 = pow2(options.min_points)
    ladder = _ladder(m0, max(m0, pow2(options.max_points)))
    target = SIZE_SAFETY * options.tolerance
    # each weight multiplies `factors` masses computed in double precision (a mass of 1 - 1e-17
    # rounds to 1): subtract that rounding error so that even an exact-looking result is a bound
    rounding = f.factors * ROUNDING

    def pilot_on(stream: int, size: int, per_point: float = 0.0) -> Estimate:
        est = estimate_points(f, points, stream, size, per_point)
        assert est is not None       # without a deadline a stop raises
        return est
    t0 = time.perf_counter()
    pilot, m_pilot = pilot_on(_PILOT_STREAM, m0), m0
    first_s = time.perf_counter() - t0
    per_point = first_s / pilot.samples
    rate = 0.5                                              # the slowest plausible rate (plain Monte Carlo)
    need = _final_size(pilot, m0, rate, tq, options, target, ladder)
    # measuring the rate (a second pilot of 4 m0) pays only when the fastest plausible rate would
    # save more than that pilot costs
    if (pilot.std_error > 0.0 and need > _MEASURE_RATE_ABOVE * m0
            and need - _final_size(pilot, m0, _MAX_RATE, tq, options, target, ladder) > 4 * m0
            and time.perf_counter() + 4.0 * first_s < deadline):
        small = pilot
        pilot, m_pilot = pilot_on(_PILOT2_STREAM, 4 * m0, per_point), 4 * m0
        rate = _MAX_RATE if pilot.std_error == 0.0 else float(
            np.clip(np.log(small.std_error / pilot.std_error) / np.log(4.0), 0.5, _MAX_RATE))
        need = _final_size(pilot, m_pilot, rate, tq, options, target, ladder)
    if pilot.value - floor < 2.0 * options.tolerance:
        return pilot, 0.0, None, per_point

    drawn = points.cached(f.dims, _FINAL_STREAM, need) is not None

    def fits(per_point: float) -> int:
        """The largest size that fits in the time left at ``per_point`` seconds a point's weight (and
        what drawing a point costs, unless the set is drawn already)."""
        cost = per_point + (0.0 if drawn else DRAW_COST.per_point(f.dims, True))
        return _largest(ladder, stop.left(deadline) / max(cost, 1e-9) / R)
    by_time = fits(per_point)
    if by_time < need:
        # the time left binds: time the first pilot again, warm (in a fresh worker its first run also
        # pays one-time costs, imports and point generation: a 5 s query stopped after 0.96 s)
        t1 = time.perf_counter()
        pilot_on(_PILOT_STREAM, m0, per_point)
        per_point = min(per_point, (time.perf_counter() - t1) / (m0 * R))
        by_time = fits(per_point)
    size = min(need, by_time)
    limit = None
    if size < need:
        limit = "time_limit"
    elif need == ladder[-1] and _margin(pilot, m_pilot, rate, tq, options, need) > target:
        limit = "max_points"
    final = estimate_points(f, points, _FINAL_STREAM, size, per_point,
                            deadline + _OVERRUN_S, keeps(f, size, options, reserved_bytes))
    if final is None:          # stopped before one block of every randomization was done: no sampled bound
        return pilot, 0.0, "time_limit", per_point
    if final.samples < size * R:
        limit = "time_limit"
    margin = tq * final.std_error + final.value * unseen_share(options.confidence, final.samples) + rounding
    return final, max(0.0, final.value - margin), limit, per_point


Objective = Callable[[np.ndarray], tuple[float, np.ndarray]]


def _surrogate(pre: Precomputed, x0: np.ndarray, U: np.ndarray, options: Options,
               points: Points) -> tuple[Objective, AffineRows | None]:
    """log of the fixed-sample estimate and its exact gradient, as a function of the plan; and the same
    objective in the compiled ascent's form when it is the prioritized one.

    The prioritized recursion in the ordering chosen at ``U`` (a fixed ordering keeps it
    smooth in the plan; its variance is far lower, so fewer points do), else the
    time-ordered one.
    """
    factor = prioritized(pre, x0, U)
    if factor is not None:
        ps = points.get(factor.dims, _OPT_STREAM, pow2(options.optimizer_points // _DENSE_POINTS_DIVISOR))
        G = np.ascontiguousarray(-factor.scale[:, None] * pre.rows.U_map[factor.perm])
        shift = G @ factor.U
        rows = AffineRows(LOG_MEAN_WEIGHT, factor.lo - shift, factor.hi - shift, G, factor.L, factor.rank, ps.points,
                          ps.normals)
        return (lambda Ux: evaluate(rows, Ux)), rows
    ps = points.get(pre.dim, _OPT_STREAM, pow2(options.optimizer_points))

    def objective(Ux: np.ndarray) -> tuple[float, np.ndarray]:
        w, dlogw = genz(pre, x0, Ux, ps.points, gradient=True)
        assert dlogw is not None
        total = w.sum()
        if total <= 0.0:
            return -1e300, np.zeros(Ux.size)
        # a sample whose mass underflowed can carry an infinite d log w with a zero weight
        used = (w > 0.0) & np.isfinite(dlogw).all(axis=0)
        return float(np.log(total / w.size)), (dlogw[:, used] @ w[used]) / total

    return objective, None


def _infeasible(x0: np.ndarray, U: np.ndarray) -> QueryResult:
    return QueryResult(x0=x0.tolist(), status="infeasible", lower_bound=0.0, estimate=0.0, std_error=0.0,
                       input_sequence=U.tolist(), bound_source="exact", chance_bound=0.0, samples=0,
                       iterations=0, message="x0 is outside the safe set: the probability is 0 for every input")


def _boole_result(x0: np.ndarray, U: np.ndarray, bound: float, chance: float, iterations: int, status: str,
                  before_sampling: bool) -> QueryResult:
    """The answer certified by Boole's exact bound alone (method chance, or no time left to sample)."""
    return QueryResult(x0=x0.tolist(), status=status, lower_bound=bound, estimate=bound, std_error=0.0,
                       input_sequence=U.tolist(), bound_source="boole", chance_bound=chance, samples=0,
                       iterations=iterations, message="time limit reached before sampling: Boole's analytic "
                       "bound is returned" if before_sampling else None)


def _one(problem: Problem, pre: Precomputed, start: InitialState, boole_only: bool, options: Options,
         given: np.ndarray | None, points: Points, deadline: float) -> QueryResult:
    t_start = time.perf_counter()
    x0 = mean_of(start)
    if isinstance(start, Belief):      # its rows (K_0 first) and their covariance; queries take its mean
        pre = with_belief(pre, problem, start)
    elif problem.initial_set is not None and not bool(problem.initial_set.contains(x0)):
        U = given if given is not None else make_feasible(problem, np.tile(interior_point(problem),
                                                                           (problem.horizon, 1)))
        return _infeasible(x0, U)
    timed_out = False
    iterations = 0
    if given is not None:
        U_c, chance = given, boole_bound(pre, x0, given)
        converged = True
    else:
        out, chance = maximize_boole(problem, pre, x0, deadline, options.max_iterations)
        U_c, iterations, converged, timed_out = out.U, out.iterations, out.converged, out.timed_out
    if boole_only or timed_out:
        return _boole_result(x0, U_c, chance, chance, iterations, "time_limit" if timed_out else (
            "checked" if given is not None else "optimal"), timed_out and not boole_only)

    U = U_c
    if given is None and chance < 1.0 - options.tolerance:
        starts = [U_c]
        if chance == 0.0:           # Boole's bound carries no information: also start from the LP plan
            lp = max_margin_plan(problem, pre, x0, deadline)
            if lp is not None:
                starts.append(lp[0])
        # the better start by the fixed-sample objective, each in the ordering chosen at it
        try:
            candidates = [(_surrogate(pre, x0, start, options, points), start) for start in starts]
        except TimeLimitExceeded:      # drawing the point sets outlasted the task: Boole's exact bound stands
            return _boole_result(x0, U_c, chance, chance, iterations, "time_limit", True)
        (objective, rows), U0 = candidates[0] if len(candidates) == 1 else max(
            candidates, key=lambda c: c[0][0](c[1])[0])
        remaining = deadline - time.perf_counter()
        opt_deadline = time.perf_counter() + (1.0 - _CERTIFY_SHARE) * remaining
        # a gain in log p that moves p by less than a fraction of the tolerance is invisible to the
        # certificate (whose margin is sized to the tolerance): stop there, not at scipy's ftol
        allowed = _NEGLIGIBLE * options.tolerance
        if rows is not None and isinstance(problem.input_set, Box):
            out = ascend(rows, U0, *limits(problem), options.max_iterations, opt_deadline, allowed, True)
        else:
            out = maximize(problem, objective, U0, options.max_iterations, opt_deadline,
                           negligible=lambda log_p, gain: bool(np.exp(log_p) * np.expm1(gain) <= allowed))
        U, timed_out = out.U, out.timed_out
        iterations += max(out.iterations, 0)
        converged = converged and out.converged
    boole_U = boole_bound(pre, x0, U)
    if time.perf_counter() >= deadline:     # no time left to sample: the better exact Boole bound
        U, bound = (U, boole_U) if boole_U >= chance else (U_c, chance)
        return _boole_result(x0, U, bound, chance, iterations, "time_limit", True)
    try:
        est, sampled, limit, per_point = certify(pre, x0, U, options, points, deadline, max(boole_U, chance))
    except TimeLimitExceeded:          # the same for the certificate's point sets
        U, bound = (U, boole_U) if boole_U >= chance else (U_c, chance)
        return _boole_result(x0, U, bound, chance, iterations, "time_limit", True)
    timed_out = timed_out or limit == "time_limit"
    lower, source = (sampled, "sampled") if sampled >= boole_U else (boole_U, "boole")
    message = None
    if source == "sampled" and limit == "max_points" and est.value - lower > options.tolerance:
        message = (f"the certificate's margin {est.value - lower:.3g} is over the tolerance {options.tolerance:g}: "
                   f"options.max_points capped the final point set at {est.samples:,} points")
    if chance > lower:
        # Boole's exact bound at the warm start beats the sampled certificate of the optimum
        # (near-certain events, where Boole is tight): return the warm start with its bound.
        U, lower, source = U_c, chance, "boole"
        size = max(est.samples // options.randomizations, 1)
        f = integrand(pre, x0, U)
        report = estimate_points(f, points, _REPORT_STREAM, size, per_point, deadline + _OVERRUN_S,
                                 keeps(f, size, options, held_bytes(pre)))
        est = Estimate(chance, 0.0, 0) if report is None else report      # out of time: Boole's bound stands alone
        message = "Boole's analytic bound at the chance-constrained inputs exceeds the sampled certificate"
    status = "time_limit" if timed_out else ("checked" if given is not None else
                                             ("optimal" if converged else "iteration_limit"))
    return QueryResult(x0=x0.tolist(), status=status, lower_bound=lower, estimate=est.value,
                       std_error=est.std_error, input_sequence=U.tolist(), bound_source=source,
                       chance_bound=chance, samples=est.samples, iterations=iterations, message=message,
                       solve_s=time.perf_counter() - t_start)


def solve_open_loop(problem: Problem, x0s: Collection[InitialState], options: Options, given: Plans = None,
                    progress: Callable[[float], None] | None = None, *,
                    boole_only: bool = False) -> tuple[list[QueryResult], bool, float]:
    """FTBU (``boole_only``: Boole's bound alone, method chance) for a batch of initial states (points or
    beliefs) sharing one precomputation and point sets; ``given`` plans are certified instead
    (:func:`~worker.engine.support.batch.given_plan`).

    Non-Gaussian disturbances go to the sampled FTBU (:func:`worker.engine.estimators.sampled.solve_sampled`),
    and so do beliefs on problems with too many stacked rows for the prioritized estimator (the
    time-ordered recursion starts from a point).
    """
    if not isinstance(problem.system.disturbance, Gaussian):
        assert not boole_only, "Boole's bound needs a Gaussian disturbance (the method declares it)"
        from ..estimators.sampled import solve_sampled
        return solve_sampled(problem, x0s, options, given, progress)
    start = time.perf_counter()
    pre, hit = cached_precompute(problem, start + options.time_limit_s)
    pre_s = 0.0 if hit else pre.seconds
    beliefs = [x for x in x0s if isinstance(x, Belief)]
    if beliefs and not boole_only and not 0 < with_belief(pre, problem, beliefs[0]).rows.lo.size <= MAX_ROWS:
        from ..estimators.sampled import solve_sampled
        return solve_sampled(problem, x0s, options, given, progress)
    with np.errstate(over="ignore", invalid="ignore"):
        if not np.isfinite(np.array([mean_of(x) for x in x0s]) @ pre.rows.x0_map.T).all():
            raise InvalidProblem("x0", "propagating these initial states overflows double precision; rescale the state")
    points = Points(options)
    results = run_batch(problem, x0s, options, start,
                        lambda i, x0, deadline: _one(problem, pre, x0, boole_only, options, given_plan(given, i),
                                                     points, deadline),
                        progress,
                        # past the limit: Boole's bound alone (a fraction of a millisecond), never less
                        lambda i, x0: _one(problem, pre, x0, True, options, given_plan(given, i), points, math.inf))
    return results, hit, pre_s
