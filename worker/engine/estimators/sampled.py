"""FTBU for any disturbance by sampling: smoothed optimization on common draws, exact binomial certificate.

Stack the interval rows ``lo <= C_k x_k <= hi`` of every step into Q rows.  With
``e_{k+1} = A_k e_k + F_k w_k`` (e_0 = 0, the full noise *including its mean*),
``x_k = Phi_k x0 + Psi_k U + e_k`` where Phi_k, Psi_k are the noise-free maps
(no constant term).  So the row values are ``Y = Cx0 x0 + CU U + C e``: the
noise part ``C e`` (S x Q) is drawn once per problem and reused for every U and
x0 (common random numbers, kept in the worker's cache per problem key).

Per initial state:

1. x0 outside the safe set: r = 0 for every plan (status ``infeasible``).
2. Warm start: Boole's chance-constrained inputs for the moment-matched Gaussian
   (skipped when the covariance is infinite: Student t with dof <= 2).
3. Maximize the log of the mean of a smoothed indicator, prod_i sigmoid(margin_i / h_i)
   over both sides of each row, with bandwidth h_i shrinking over ``_BANDWIDTHS``
   times the row's noise standard deviation (L-BFGS-B / SLSQP via
   :func:`worker.engine.optimizers.inputs.maximize`), then a pattern search on the *unsmoothed*
   empirical count (the true objective on these draws is piecewise constant).
4. Certify on fresh, independent trajectories: k hits of n give the exact one-sided
   Clopper-Pearson bound ``beta.ppf(1 - confidence, k, n - k + 1)``.  n is sized so
   the normal-approximation margin z sqrt(p (1-p) / n) meets ``options.tolerance``
   at the optimizer's estimate p (and n >= log(1/alpha) / tolerance, the count an
   all-hit sample needs), at least _MIN_CERT, and cut short only by the time left (status ``time_limit``).

A Gaussian belief x0 ~ N(m, S0) samples x0 on each trajectory: the rows gain the
x0 term ``Cx0 (x0 - m)`` and K_0 (x0 in the initial set) as rows of their own,
first; queries pass m where a point x0 goes.

``Samples`` disturbances: the rows are shuffled (seeded by ``options.seed``, never
by the data) and split; the optimizer resamples trajectories from the first
``1 - _HOLDOUT`` share, and the certificate uses the held-out rows grouped into
floor(held_out / N) trajectories of N distinct rows (no replacement, no bootstrap),
``bound_source="clopper_pearson_holdout"``.  A given plan is certified on all rows.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from dataclasses import dataclass

import numpy as np
from scipy.special import expit, logsumexp
from scipy.stats import beta, norm

from ..model.belief import Belief, InitialState, mean_of
from ..model.disturbances import Gaussian, Samples
from ..model.errors import InvalidProblem
from ..model.problem import Options, Problem, QueryResult, System
from ..model.sets import intervals_of, stack_intervals
from ..optimizers.chance import maximize_boole
from ..optimizers.inputs import interior_point, make_feasible, maximize
from ..optimizers.pattern import pattern_search
from ..support.batch import Plans, given_plan, run_batch, x0_stream
from ..support.cache import CACHE
from ..support.precompute import cached_precompute, with_belief

__all__ = ["solve_sampled", "clopper_pearson_lower", "hit_count"]

OPT_SAMPLES = 20_000         # common-random-number trajectories for the optimizer
_MIN_CERT, _MAX_CERT = 2_000, 1 << 40   # the time left, not a count, bounds a certificate (chunks bound memory)
CHUNK = 1 << 15             # certification trajectories per batch
_HOLDOUT = 0.75              # share of Samples rows kept for the certificate
_BANDWIDTHS = (0.3, 0.1, 0.03)
_POLISH_HALVINGS = 6
_OPT_STREAM, _CERT_STREAM = 10, 11


@dataclass(frozen=True, eq=False)
class _Rows:
    """The stacked constraint rows of the tube as affine maps of (x0, U) plus noise."""

    Cx0: np.ndarray     # (Q, n)
    CU: np.ndarray      # (Q, N m), U flattened row-major
    lo: np.ndarray      # (Q,)
    hi: np.ndarray      # (Q,)
    C: tuple[np.ndarray, ...]   # per step, the rows acting on x_{k+1}
    x0_root: np.ndarray | None = None   # a belief: the square root of its covariance (n x r)
    lead: int = 0               # a belief: the rows of K_0, before the steps' rows


def _rows(problem: Problem) -> _Rows:
    n, m, N = problem.n, problem.m, problem.horizon
    Phi, Psi = np.eye(n), np.zeros((n, N * m))
    parts, Cx0, CU = [], [], []
    for k in range(N):
        Phi = problem.As[k] @ Phi
        Psi = problem.As[k] @ Psi
        Psi[:, k * m:(k + 1) * m] += problem.Bs[k]
        iv = intervals_of(problem.tube[k])
        parts.append(iv)
        Cx0.append(iv.C @ Phi)
        CU.append(iv.C @ Psi)
    iv = stack_intervals(parts)
    return _Rows(np.vstack(Cx0), np.vstack(CU), iv.lo, iv.hi, tuple(p.C for p in parts))


def _noise_rows(problem: Problem, rows: _Rows, W: np.ndarray, Z: np.ndarray | None = None) -> np.ndarray:
    """Row values ``C e`` (S, Q) of the noise part for disturbance draws W (S, N, p); with a belief,
    plus ``Cx0 x0_root z`` for its standard normal draws Z (S, r)."""
    e = np.zeros((W.shape[0], problem.n))
    out = [np.zeros((W.shape[0], rows.lead))]
    for k in range(problem.horizon):
        e = e @ problem.As[k].T + W[:, k] @ problem.Fs[k].T
        out.append(e @ rows.C[k].T)
    noise = np.hstack(out)
    if rows.x0_root is not None:
        assert Z is not None, "a belief's rows need its draws"
        noise += (Z @ rows.x0_root.T) @ rows.Cx0.T
    return noise


def _x0_draws(rows: _Rows, rng: np.random.Generator, size: int) -> np.ndarray | None:
    return None if rows.x0_root is None else rng.standard_normal((size, rows.x0_root.shape[1]))


def hit_count(rows: _Rows, noise: np.ndarray, x0: np.ndarray, U: np.ndarray) -> int:
    """Trajectories (rows of ``noise``) that stay in the tube under the plan U."""
    y = noise + (rows.Cx0 @ x0 + rows.CU @ U.ravel())
    return int(np.count_nonzero(np.all((y >= rows.lo) & (y <= rows.hi), axis=1)))


def clopper_pearson_lower(k: int, n: int, confidence: float) -> float:
    """Exact one-sided lower confidence bound on a binomial proportion from k successes in n trials."""
    if k <= 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, k, n - k + 1))


@dataclass(frozen=True, eq=False)
class _Draws:
    rows: _Rows
    noise: np.ndarray             # (OPT_SAMPLES, Q) optimizer trajectories
    held_out: np.ndarray | None   # Samples only: held-out rows, shuffled
    seconds_per_sample: float


def _draws(problem: Problem, options: Options) -> tuple[_Draws, bool]:
    """Optimizer trajectories (and, for Samples, the held-out rows), cached per (problem, seed)."""
    return CACHE.get_or_build(("sampled", problem.key(), options.seed), lambda: _new_draws(problem, options))


def _new_draws(problem: Problem, options: Options) -> _Draws:
    t0 = time.perf_counter()
    d = problem.system.disturbance
    N, p = problem.horizon, problem.p
    rows = _rows(problem)
    rng = np.random.default_rng(np.random.SeedSequence([options.seed, _OPT_STREAM]))
    held = None
    if isinstance(d, Samples):
        data = d.samples[rng.permutation(d.count)]
        n_opt = d.count - int(np.floor(_HOLDOUT * d.count))
        if (d.count - n_opt) // N < 1:
            raise InvalidProblem("system.disturbance.samples",
                                 f"{d.count} rows leave no held-out trajectory of {N} draws")
        held = data[n_opt:]
        W = data[:n_opt][rng.integers(0, n_opt, OPT_SAMPLES * N)].reshape(OPT_SAMPLES, N, p)
    else:
        W = d.sample(rng, OPT_SAMPLES * N).reshape(OPT_SAMPLES, N, p)
    noise = _noise_rows(problem, rows, W)
    return _Draws(rows, noise, held, (time.perf_counter() - t0) / OPT_SAMPLES)


def _belief_draws(problem: Problem, draws: _Draws, belief: Belief, options: Options) -> _Draws:
    """``draws`` for x0 ~ belief: K_0's rows first, x0 drawn on every optimizer trajectory (cached)."""
    def build() -> _Draws:
        r = draws.rows
        iv = intervals_of(problem.initial_set) if problem.initial_set is not None else None
        q = 0 if iv is None else iv.lo.size
        parts = [(r.Cx0, r.CU, r.lo, r.hi)] if iv is None else [
            (iv.C, np.zeros((q, r.CU.shape[1])), iv.lo, iv.hi), (r.Cx0, r.CU, r.lo, r.hi)]
        Cx0, CU, lo, hi = (np.vstack(c) if c[0].ndim == 2 else np.concatenate(c) for c in zip(*parts, strict=True))
        rows = _Rows(Cx0, CU, lo, hi, C=r.C, x0_root=belief.root, lead=q)
        rng = np.random.default_rng(np.random.SeedSequence([options.seed, _OPT_STREAM, 1]))
        Z = _x0_draws(rows, rng, draws.noise.shape[0])
        assert Z is not None
        noise = np.hstack([np.zeros((Z.shape[0], q)), draws.noise]) + (Z @ belief.root.T) @ rows.Cx0.T
        return _Draws(rows, noise, draws.held_out, draws.seconds_per_sample)
    value, _ = CACHE.get_or_build(("sampled", problem.key(), options.seed, "belief", belief.key()), build)
    return value


def _moment_gaussian(problem: Problem) -> Problem | None:
    """The same problem with a Gaussian of the disturbance's mean and covariance (None if infinite)."""
    d = problem.system.disturbance
    try:
        g = Gaussian(d.mean_vector(), d.covariance())
    except InvalidProblem:
        return None
    return Problem(System(problem.As, problem.Bs, g, F=problem.Fs), problem.horizon, problem.input_set,
                   problem.tube, problem.initial_set)


def _smoothed(draws: _Draws, x0: np.ndarray, h: np.ndarray) -> Callable[[np.ndarray], tuple[float, np.ndarray]]:
    """log mean_s prod_i sigmoid((y_si - lo_i)/h_i) sigmoid((hi_i - y_si)/h_i) and its gradient in U."""
    rows, noise = draws.rows, draws.noise
    base = noise + rows.Cx0 @ x0

    def fun(U: np.ndarray) -> tuple[float, np.ndarray]:
        y = base + rows.CU @ U.ravel()
        a = (y - rows.lo) / h
        b = (rows.hi - y) / h
        g = -(np.logaddexp(0.0, -a) + np.logaddexp(0.0, -b)).sum(axis=1)
        total = logsumexp(g)
        weights = np.exp(g - total)
        dy = (expit(-a) - expit(-b)) / h
        return float(total - np.log(g.size)), (weights @ dy) @ rows.CU
    return fun


def _polish(problem: Problem, draws: _Draws, x0: np.ndarray, U: np.ndarray, deadline: float) -> tuple[np.ndarray, bool]:
    """Pattern search on the empirical hit count from U (steps of 0.05 input widths, each trial made feasible)."""
    box = problem.input_set.bounding_box()
    width = np.where(np.isfinite(box.upper - box.lower), box.upper - box.lower, 1.0)
    step = np.tile(0.05 * np.maximum(width, 1e-12), problem.horizon)

    def score(flat: np.ndarray) -> float:
        return hit_count(draws.rows, draws.noise, x0, flat.reshape(U.shape))

    def feasible(trial: np.ndarray, _i: int) -> np.ndarray:
        return make_feasible(problem, trial.reshape(U.shape)).ravel()

    out, _, timed_out = pattern_search(U, score, score(U.ravel()), step, feasible, _POLISH_HALVINGS, deadline)
    return out, timed_out


def _optimize(problem: Problem, draws: _Draws, x0: np.ndarray, options: Options, deadline: float,
              belief: Belief | None) -> tuple[np.ndarray, int, bool]:
    """(U, iterations, timed_out): warm start, shrinking-bandwidth smoothed ascent, polish."""
    U = np.tile(interior_point(problem), (problem.horizon, 1))
    iterations = 0
    gp = _moment_gaussian(problem)
    if gp is not None:
        pre = cached_precompute(gp)[0]
        if belief is not None:
            pre = with_belief(pre, gp, belief)
        out, _ = maximize_boole(gp, pre, x0, deadline, options.max_iterations)
        U, iterations = out.U, out.iterations
        if out.timed_out:
            return U, iterations, True
    sd = draws.noise.std(axis=0)
    floor = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(draws.rows.lo), draws.rows.lo, 0.0)))
    for frac in _BANDWIDTHS:
        out = maximize(problem, _smoothed(draws, x0, np.maximum(frac * sd, floor)), U, options.max_iterations,
                       deadline)
        U, iterations = out.U, iterations + max(out.iterations, 0)
        if out.timed_out:
            return U, iterations, True
    U, timed_out = _polish(problem, draws, x0, U, deadline)
    return U, iterations, timed_out


def _certify(problem: Problem, draws: _Draws, x0: np.ndarray, U: np.ndarray, options: Options, deadline: float,
             p_hat: float, all_rows: bool, stream: int) -> tuple[int, int, bool]:
    """(hits, trajectories, timed_out) on trajectories independent of the optimizer's."""
    d = problem.system.disturbance
    N, p = problem.horizon, problem.p
    if isinstance(d, Samples):
        data = d.samples if all_rows else draws.held_out
        assert data is not None       # Samples disturbances always hold rows out
        n = data.shape[0] // N
        W = data[:n * N].reshape(n, N, p)
        Z = _x0_draws(draws.rows, np.random.default_rng(np.random.SeedSequence([options.seed, _CERT_STREAM, stream])),
                      n)
        return hit_count(draws.rows, _noise_rows(problem, draws.rows, W, Z), x0, U), n, False
    alpha = 1.0 - options.confidence
    z = float(norm.ppf(options.confidence))
    tol = options.tolerance
    # each term capped at _MAX_CERT before it is squared or rounded: no tolerance > 0 overflows
    cap = float(_MAX_CERT)
    need = max(min(z * np.sqrt(p_hat * (1.0 - p_hat)) / tol, np.sqrt(cap)) ** 2, min(np.log(1.0 / alpha) / tol, cap))
    need = int(np.clip(np.ceil(need), _MIN_CERT, _MAX_CERT))
    budget = max(deadline - time.perf_counter(), 0.0) / max(2.0 * draws.seconds_per_sample, 1e-9)
    n = int(min(need, max(_MIN_CERT, budget)))
    rng = np.random.default_rng(np.random.SeedSequence([options.seed, _CERT_STREAM, stream]))
    hits = 0
    for start in range(0, n, CHUNK):
        size = min(CHUNK, n - start)
        W = d.sample(rng, size * N).reshape(size, N, p)
        Z = _x0_draws(draws.rows, rng, size)
        hits += hit_count(draws.rows, _noise_rows(problem, draws.rows, W, Z), x0, U)
    return hits, n, n < need


def _one(problem: Problem, draws: _Draws, start: InitialState, options: Options, given: np.ndarray | None,
         deadline: float, stream: int) -> QueryResult:
    belief = start if isinstance(start, Belief) else None
    x0 = mean_of(start)
    if belief is not None:
        draws = _belief_draws(problem, draws, belief, options)
    elif problem.initial_set is not None and not bool(problem.initial_set.contains(x0)):
        U = given if given is not None else make_feasible(problem, np.tile(interior_point(problem),
                                                                           (problem.horizon, 1)))
        return QueryResult(x0=x0.tolist(), status="infeasible", lower_bound=0.0, estimate=0.0, std_error=0.0,
                           input_sequence=U.tolist(), bound_source="exact", samples=0, iterations=0,
                           message="x0 is outside the safe set: the probability is 0 for every input")
    holdout = isinstance(problem.system.disturbance, Samples)
    if given is not None:
        U, iterations, timed_out = given, 0, False
    else:
        opt_deadline = time.perf_counter() + 0.7 * max(deadline - time.perf_counter(), 0.0)
        U, iterations, timed_out = _optimize(problem, draws, x0, options, opt_deadline, belief)
    p_hat = hit_count(draws.rows, draws.noise, x0, U) / draws.noise.shape[0]
    hits, n, cert_timed_out = _certify(problem, draws, x0, U, options, deadline, p_hat, given is not None, stream)
    est = hits / n
    status = "time_limit" if (timed_out or cert_timed_out) else ("checked" if given is not None else "optimal")
    message = None
    if holdout:
        message = (f"certified on {n} trajectories of {problem.horizon} distinct " +
                   ("rows (all samples: the plan was given)" if given is not None else
                    "held-out rows; the optimizer saw the other rows only"))
    return QueryResult(x0=x0.tolist(), status=status, lower_bound=clopper_pearson_lower(hits, n, options.confidence),
                       estimate=est, std_error=float(np.sqrt(est * (1.0 - est) / n)), input_sequence=U.tolist(),
                       bound_source="clopper_pearson_holdout" if holdout else "clopper_pearson", chance_bound=None,
                       samples=n, iterations=iterations, message=message)


def solve_sampled(problem: Problem, x0s: Collection[InitialState], options: Options, given: Plans = None,
                  progress: Callable[[float], None] | None = None) -> tuple[list[QueryResult], bool, float]:
    """FTBU by sampling for a batch of initial states sharing one set of optimizer draws.

    Same signature and return as :func:`worker.engine.solvers.ftbu.solve_open_loop`; works for every
    disturbance type (the Gaussian one included, for comparison with its exact estimator).
    """
    start = time.perf_counter()
    draws, hit = _draws(problem, options)
    pre_s = 0.0 if hit else time.perf_counter() - start
    results = run_batch(problem, x0s, options, start,
                        lambda i, x0, deadline: _one(problem, draws, x0, options, given_plan(given, i), deadline,
                                                     x0_stream(x0)),
                        progress)
    return results, hit, pre_s
