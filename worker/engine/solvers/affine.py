"""Affine disturbance-feedback policies for Gaussian disturbances: optimize on common draws, certify afresh.

The policy is ``u_k = sat(d_k + sum_{j<k} K_{k,j} e_j)`` with the observed innovations
``e_j = x_{j+1} - A_j x_j - B_j u_j`` (= F_j w_j, whatever the applied input was), ``sat`` the
identity on the input set U that maps everything into U (clipping for a box, a radial
pull toward the Chebyshev centre for a polytope).  Per initial state:

1. The open-loop FTBU plan and its certificate (:mod:`worker.engine.solvers.ftbu`): K = 0.
2. A search on common random draws (``_OPT_SAMPLES`` trajectories, drawn once): finite-horizon
   LQR gains on the deviation from the nominal trajectory (state weights from the tube's
   interval rows, an input weight ``rho`` on a log grid), converted *exactly* to innovation
   form (:func:`innovation_form`) and scored by the saturated loop's hit count; from the
   best, L-BFGS over the full (d, K) on a smoothed saturated-loop objective (box input
   sets; a polytope gets a pattern search on the offsets instead).  Offsets may leave U:
   the saturation makes any offset implementable.
3. On fresh validation draws (still the optimizer's side), the policy is kept only if its
   predicted certified value beats the open loop's success rate by more than the noise.
   Then it is certified on fresh draws: by plain simulation of the saturated loop with an
   exact one-sided Clopper-Pearson bound (``saturated_mc``), and/or by the Gaussian
   polytope probability of the joint event "every state in its tube set and every
   *unsaturated* input in U" (``joint``), a lower bound for the saturated loop since
   saturation is then inactive.  The joint event's rows are affine in the whitened noise;
   they go through the same prioritized RQMC estimator and certificate sizing as FTBU.
   Which certificates run is decided from the validation draws alone; when both run each
   gets half the risk (union bound).  Otherwise the open-loop result is returned unchanged
   (K = 0, FTBU's certificate).

A given policy (:func:`given_policy`: innovation form, or a tracking controller
``u_k = sat(u_ref_k + K_k (x_k - x_ref_k))``) skips steps 1-2: a pilot on its own stream decides
which certificates run, the saturated Monte Carlo simulating the loop as flown (a tracking
controller's feedback acts on the state reached) and the joint event using the exact innovation
form of its unsaturated law (the loops coincide wherever nothing saturates).

A Gaussian belief x0 ~ N(m, S0) (:class:`~worker.engine.model.belief.Belief`): the probability is over
x0 and the disturbance together, x0 in K_0 included.  The innovations do not see x0 (e_j = F_j w_j),
so a policy reacts to the observed initial state through its own term ``X_k x_0``
(``Policy.x0_feedback``): u_k = sat(d_k + X_k x_0 + sum_{j<k} K_{k,j} e_j).  Every simulated
trajectory starts from its own x_0 = m + R_0 z_0 (its z_0 drawn with its disturbance, on the
stream of its purpose: search, validation, certificate, check) and fails when x_0 is outside K_0;
the joint event gains the rows of K_0 and the x_0 columns of every row.

The search space and its stages are measured choices: see ``docs/affine.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import norm

from ..estimators.closedloop import Loop, hits, loop_data, smoothed
from ..estimators.dense import MAX_ROWS, factor_rows, weights
from ..estimators.montecarlo import MonteCarlo
from ..estimators.sampled import clopper_pearson_lower
from ..model.belief import Belief, InitialState, mean_of
from ..model.errors import InvalidProblem
from ..model.problem import Gaussian, Options, Problem, QueryResult
from ..model.sets import Box, Polytope, intervals_of
from ..optimizers.inputs import interior_point
from ..optimizers.pattern import pattern_search
from ..support import stop
from ..support.batch import run_batch
from ..support.precompute import Precomputed, cached_precompute, held_bytes
from .ftbu import Integrand, Points, certify_estimator, solve_open_loop

__all__ = ["Policy", "Tracking", "Given", "Draws", "given_policy", "open_loop", "saturate", "draw_normals",
           "innovations", "simulate", "closed_loop_monte_carlo",
           "input_box", "nominal_trajectory", "state_weights", "lqr_gains", "innovation_form", "joint_bound",
           "solve_affine"]

_OPT_SAMPLES = 2048             # common-random-number trajectories for the search
VAL_SAMPLES = 8192              # fresh optimizer-side trajectories deciding feedback vs open loop
_ASCENT_ITERATIONS = 30         # L-BFGS iterations on the smoothed objective (measured: enough on CWH and DI)
_RHOS = 10.0 ** np.arange(-3.0, 3.25, 0.5)   # LQR input weights tried
_OFFSET_RANGE = 5.0             # offsets searched within the input box's centre +- this many half-widths
_SOFT_INPUT, _SOFT_ROWS = 0.05, 0.1   # smoothing widths: input half-widths, row noise scales
_HALVINGS = 5                   # pattern-search step halvings
_MIN_CERT, _MAX_CERT = 4_000, 1 << 17   # 2^17: a Clopper-Pearson margin <= 0.0033 at p = 1/2, c = 0.99
CHUNK = 1 << 15                 # simulated trajectories per batch
_FTBU_SHARE, _SEARCH_SHARE = 0.35, 0.4   # of each query's budget (the rest certifies)
_OPT_STREAM, _VAL_STREAM, _SAT_STREAM = 20, 23, 21
_JOINT_SEED = 0x5AFF1E          # joint-event point sets: a seed apart from FTBU's own certificate points


@dataclass(frozen=True)
class Policy:
    """``u_k = sat(offsets[k] + x0_feedback[k m:(k+1) m] @ x_0 + sum_{j<k} feedback[k m:(k+1) m, j n:(j+1) n] @ e_j)``.

    ``x0_feedback`` (None: zero) reacts to the observed initial state: it matters for a belief about
    x0 only (for a point x_0 it is a constant, folded into the offsets).
    """

    offsets: np.ndarray     # (N, m)
    feedback: np.ndarray    # (N m, N n), block strictly lower triangular
    x0_feedback: np.ndarray | None = None   # (N m, n)

    def as_dict(self, problem: Problem) -> dict[str, Any]:
        """The policy as the answer gives it, with the saturation map it is certified with (:func:`saturate`):
        ``"clip"`` for a box input set, ``"radial"`` toward ``centre`` for a polytope."""
        radial = isinstance(problem.input_set, Polytope)
        return {"offsets": self.offsets.tolist(), "feedback": self.feedback.tolist(),
                "x0_feedback": None if self.x0_feedback is None else self.x0_feedback.tolist(),
                "saturation": "radial" if radial else "clip", "centre": _centre(problem).tolist() if radial else None}

    @classmethod
    def from_dict(cls, spec: dict[str, Any]) -> Policy:
        """The policy of an answer's (or a checked request's) ``{"offsets", "feedback", "x0_feedback"}``."""
        X = spec.get("x0_feedback")
        return cls(np.asarray(spec["offsets"], float), np.asarray(spec["feedback"], float),
                   None if X is None else np.asarray(X, float))


def open_loop(U: np.ndarray, n: int) -> Policy:
    """The open-loop plan U as a policy (K = 0)."""
    N, m = U.shape
    return Policy(np.array(U, float), np.zeros((N * m, N * n)))


@dataclass(frozen=True)
class Tracking:
    """A tracking controller ``u_k = sat(u_ref[k] + gain[k] (x_k - x_ref[k]))``, x_k the state reached."""

    u_ref: np.ndarray       # (N, m)
    x_ref: np.ndarray       # (N, n)
    gain: np.ndarray        # (N, m, n)

    def innovation_form(self, problem: Problem, start: InitialState) -> Policy:
        """The unsaturated law written exactly on innovations (DESIGN 5e): equal to it on every
        trajectory on which no input saturates.  The reference's own drift
        c_k = x_ref[k+1] - A_k x_ref[k] - B_k u_ref[k] enters the offsets, delta_0 = x0 - x_ref[0]:
        for a point x0 a constant, for a belief the x0 feedback X_k = K_k M_{k-1} ... M_0."""
        N = problem.horizon
        drift = np.zeros((N, problem.n))
        for k in range(N - 1):
            drift[k] = self.x_ref[k + 1] - problem.As[k] @ self.x_ref[k] - problem.Bs[k] @ self.u_ref[k]
        point = None if isinstance(start, Belief) else np.asarray(start, float)
        return _feedback_form(problem, list(self.gain), self.u_ref, drift, self.x_ref[0], point)


Given = Policy | Tracking
"""A policy to certify as given: innovation form, or a tracking controller."""


def given_policy(problem: Problem, spec: dict[str, Any]) -> Given:
    """``{"offsets", "feedback"}`` or ``{"u_ref", "x_ref", "gain"}`` as a policy of ``problem``;
    :class:`InvalidProblem` naming ``policy.<field>`` for a wrong shape, a non-finite entry or a
    non-causal feedback (a block K_{k,j} with j >= k that is not zero)."""
    N, n, m = problem.horizon, problem.n, problem.m

    def array(name: str, shape: tuple[int, ...], what: str) -> np.ndarray:
        try:
            a = np.asarray(spec[name], dtype=float)
        except (ValueError, TypeError):
            raise InvalidProblem(f"policy.{name}", f"expected {what}") from None
        if a.shape != shape:
            raise InvalidProblem(f"policy.{name}", f"expected {what}, got shape {' x '.join(map(str, a.shape))}")
        if not np.isfinite(a).all():
            raise InvalidProblem(f"policy.{name}", "entries must be finite")
        return a

    if "gain" in spec or "u_ref" in spec or "x_ref" in spec:
        return Tracking(array("u_ref", (N, m), f"{N} x {m} (horizon x m)"),
                        array("x_ref", (N, n), f"{N} x {n} (horizon x n)"),
                        array("gain", (N, m, n), f"{N} x {m} x {n} (horizon x m x n)"))
    offsets = array("offsets", (N, m), f"{N} x {m} (horizon x m)")
    feedback = array("feedback", (N * m, N * n), f"{N * m} x {N * n} (horizon m x horizon n)")
    causal = np.kron(np.tril(np.ones((N, N)), -1), np.ones((m, n))).astype(bool)
    if np.any(feedback[~causal] != 0.0):
        raise InvalidProblem("policy.feedback", "block (k, j) must be zero for j >= k (u_k can only react to "
                             "the innovations e_0..e_{k-1} already observed)")
    X = None if spec.get("x0_feedback") is None else array("x0_feedback", (N * m, n),
                                                          f"{N * m} x {n} (horizon m x n)")
    return Policy(offsets, feedback, X)


def saturate(problem: Problem, V: np.ndarray) -> np.ndarray:
    """Rows of ``V`` (..., m) mapped into the input set; the identity on it.

    Box: clipping.  Polytope ``H u <= g``: the pull ``c + (u - c) / t`` toward the Chebyshev
    centre c, t = max_i (H (u - c))_i / (g - H c)_i, when t > 1 (rows still outside after
    rounding go to c itself), so every returned input satisfies the constraints exactly.
    """
    s = problem.input_set
    if isinstance(s, Box):
        return np.clip(V, s.lower, s.upper)
    assert isinstance(s, Polytope)
    c = _centre(problem)
    slack = s.g - s.H @ c
    D = V - c
    t = np.max((D @ s.H.T) / slack, axis=-1, keepdims=True)
    out = np.where(t > 1.0, c + D / np.maximum(t, 1.0) * (1.0 - 1e-12), V)
    bad = np.any(out @ s.H.T > s.g, axis=-1)
    out[bad] = c
    return out


def _centre(problem: Problem) -> np.ndarray:
    c = interior_point(problem)
    s = problem.input_set
    if isinstance(s, Polytope) and not np.all(s.H @ c < s.g):
        raise InvalidProblem("input_set", "method affine needs an input polytope with a nonempty interior")
    return c


def input_box(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-widths of the input set's bounding box (unbounded sides: width 1)."""
    b = problem.input_set if isinstance(problem.input_set, Box) else problem.input_set.bounding_box()
    c = interior_point(problem)
    half = np.where(np.isfinite(b.lower) & np.isfinite(b.upper), 0.5 * (b.upper - b.lower), 1.0)
    return c, np.maximum(half, 1e-12)


@dataclass(frozen=True)
class Draws:
    """The standard normals of S trajectories: the disturbance's ``Z`` (S, N, r), e_k = F_k (mean + L z_k),
    and a belief's ``Z0`` (S, r0), x_0 = m + R_0 z_0 (r0 = 0 for a point)."""

    Z: np.ndarray
    Z0: np.ndarray

    def initial_states(self, start: InitialState) -> np.ndarray:
        """x_0 of every trajectory: (S, n)."""
        x0, root = _start(start)
        return x0 + self.Z0 @ root.T


def _start(start: InitialState) -> tuple[np.ndarray, np.ndarray]:
    """(the point or the belief's mean, the belief's square root R_0; n x 0 for a point)."""
    if isinstance(start, Belief):
        return start.mean, start.root
    x0 = np.asarray(start, float)
    return x0, np.zeros((x0.size, 0))


def draw_normals(problem: Problem, rng: np.random.Generator, samples: int,
                 start: InitialState | None = None) -> Draws:
    """The normals of ``samples`` trajectories from ``start`` (a point, or None: no x0 draws; a belief: its z_0
    after the disturbance's, from the same generator)."""
    d = problem.system.disturbance
    assert isinstance(d, Gaussian)
    Z = rng.standard_normal((samples, problem.horizon, d.sqrt().shape[1]))
    r0 = start.root.shape[1] if isinstance(start, Belief) else 0
    return Draws(Z, rng.standard_normal((samples, r0)) if r0 else np.zeros((samples, 0)))


def innovations(problem: Problem, Z: np.ndarray) -> np.ndarray:
    """The innovations e_k = F_k w_k of the normals Z (S, N, r): shape (S, N, n)."""
    loop = _loop(problem)
    return np.einsum("knr,skr->skn", loop.G, Z) + loop.ebar


def _loop(problem: Problem) -> Loop:
    """The problem's packed closed-loop data (built once per cached precomputation)."""
    return cached_precompute(problem)[0].derived("affine.loop", lambda: loop_data(problem, _centre(problem)))


def simulate(problem: Problem, start: InitialState, policy: Given, draws: Draws) -> tuple[np.ndarray, np.ndarray]:
    """The saturated closed loop on ``draws`` (:func:`draw_normals`), compiled
    (:mod:`worker.engine.estimators.closedloop`): per trajectory (tube kept, joint event), the joint
    event also asking every unsaturated input to lie in U (saturation inactive).  A tracking
    controller runs as flown: its feedback acts on the state reached, saturation included.  From a
    belief each trajectory starts at its own x_0, which must lie in K_0; a point's K_0 membership is
    the caller's."""
    return _hits(_loop(problem), start, policy, draws)


def _hits(loop: Loop, start: InitialState, policy: Given, draws: Draws) -> tuple[np.ndarray, np.ndarray]:
    x0, root = _start(start)
    if isinstance(policy, Tracking):      # u = (u_ref - K x_ref) + K x
        offsets = policy.u_ref - np.einsum("kij,kj->ki", policy.gain, policy.x_ref)
        return hits(loop, x0, offsets, None, draws.Z, policy.gain, root=root, Z0=draws.Z0)
    return hits(loop, x0, policy.offsets, policy.feedback, draws.Z, x0_feedback=policy.x0_feedback, root=root,
                Z0=draws.Z0)


def closed_loop_monte_carlo(problem: Problem, start: InitialState, policy: Given, samples: int,
                            seed: int = 0, deadline: float = math.inf) -> MonteCarlo:
    """Plain Monte Carlo of the saturated closed loop (the ``mc_samples`` check; a belief draws x0 on every
    trajectory); past ``deadline`` it stops after the current chunk and reports the trajectories drawn."""
    hits_, done = _count(problem, start, policy, samples, np.random.default_rng(seed), deadline)
    p = hits_ / max(done, 1)
    return MonteCarlo(p, float(np.sqrt(p * (1.0 - p) / max(done, 1))), done)


def _count(problem: Problem, start: InitialState, policy: Given, samples: int, rng: np.random.Generator,
           deadline: float = math.inf) -> tuple[int, int]:
    """(hits, trajectories simulated): ``samples``, or fewer when stopped (past ``deadline`` or the task's
    stop, after at least one chunk; the stopping time never depends on the hits)."""
    if (not isinstance(start, Belief) and problem.initial_set is not None
            and not bool(problem.initial_set.contains(start))):
        return 0, samples
    loop = _loop(problem)
    r0 = start.root.shape[1] if isinstance(start, Belief) else 0
    # chunks of about 1 MB of normals, drawn into reused buffers (a fresh array per chunk
    # costs its page faults: measured 2.3x slower to fill)
    size = int(min(CHUNK, samples, max(1024, (1 << 17) // (problem.horizon * loop.G.shape[2] + r0))))
    Z, Z0 = np.empty((size, problem.horizon, loop.G.shape[2])), np.empty((size, r0))
    total = done = 0
    while done < samples and not (done and stop.past(deadline)):
        k = min(size, samples - done)
        draws = Draws(Z[:k], Z0[:k])
        rng.standard_normal(out=draws.Z)
        if r0:
            rng.standard_normal(out=draws.Z0)
        total += int(_hits(loop, start, policy, draws)[0].sum())
        done += k
    return total, done


# --- the structured gain family ---------------------------------------------------------------


def nominal_trajectory(problem: Problem, x0: np.ndarray, U: np.ndarray, e_mean: np.ndarray) -> np.ndarray:
    """Mean states x_1..x_N under the open-loop plan U: (N, n)."""
    xs, x = [], np.asarray(x0, float)
    for k in range(problem.horizon):
        x = problem.As[k] @ x + problem.Bs[k] @ U[k] + e_mean[k]
        xs.append(x)
    return np.array(xs)


def state_weights(problem: Problem, nominal: np.ndarray) -> list[np.ndarray]:
    """Q_k = sum_i c_i c_i^T / w_i^2 over the interval rows of K_k, w_i the half-width of a
    two-sided row or the nominal margin of a one-sided one (the deviations that matter)."""
    Qs = []
    for k, s in enumerate(problem.tube):
        iv = intervals_of(s)
        c = iv.C @ nominal[k]
        two = np.isfinite(iv.lo) & np.isfinite(iv.hi)
        with np.errstate(invalid="ignore"):
            margin = np.minimum(np.abs(iv.hi - c), np.abs(c - iv.lo))
        w = np.where(two, 0.5 * (iv.hi - iv.lo), margin)
        wt = np.where(np.isfinite(w), 1.0 / np.maximum(w, 1e-9) ** 2, 0.0)
        Qs.append(iv.C.T @ (wt[:, None] * iv.C))
    return Qs


def lqr_gains(problem: Problem, Qs: list[np.ndarray], R: np.ndarray) -> list[np.ndarray]:
    """Finite-horizon LQR gains K_k (m x n), u_k = K_k x_k, for stage costs x_{k+1}^T Q_k x_{k+1} + u_k^T R u_k."""
    P = np.zeros((problem.n, problem.n))
    gains: list[np.ndarray] = []
    for k in range(problem.horizon - 1, -1, -1):
        A, B = problem.As[k], problem.Bs[k]
        P = P + Qs[k]
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        gains.append(K)
        P = A.T @ P @ (A + B @ K)
        P = 0.5 * (P + P.T)
    return gains[::-1]


def innovation_form(problem: Problem, gains: list[np.ndarray], U: np.ndarray, e_mean: np.ndarray,
                    belief: Belief | None = None) -> Policy:
    """The unsaturated policy ``u_k = U_k + K_k (x_k - xbar_k)`` (xbar the mean trajectory under U; from a
    ``belief``, from its mean) written exactly on innovations: deviations obey
    delta_{k+1} = (A_k + B_k K_k) delta_k + e_k - E e_k, delta_0 = 0 for a point, x_0 - mean for a belief."""
    if belief is None:
        return _feedback_form(problem, gains, U, e_mean, np.zeros(problem.n), np.zeros(problem.n))
    return _feedback_form(problem, gains, U, e_mean, belief.mean, None)


def _feedback_form(problem: Problem, gains: list[np.ndarray], u_ref: np.ndarray, drift: np.ndarray,
                   x_ref0: np.ndarray, x0: np.ndarray | None) -> Policy:
    """``u_k = u_ref_k + K_k delta_k`` with delta_0 = x_0 - x_ref0, delta_{k+1} = M_k delta_k + e_k - drift_k
    (M_k = A_k + B_k K_k) on innovations: block (k, j) = K_k M_{k-1} ... M_{j+1}, offsets u_ref_k + K_k mu_k
    with the deterministic part mu_{k+1} = M_k mu_k - drift_k.  For a point ``x0``, mu_0 = x0 - x_ref0;
    for None (x_0 random, a belief) mu_0 = -x_ref0 and x_0 is fed back: X_k = K_k M_{k-1} ... M_0."""
    N, n, m = problem.horizon, problem.n, problem.m
    feedback = np.zeros((N * m, N * n))
    for j in range(N - 1):
        T = np.eye(n)                      # maps e_j to delta_{j+1}, then onward
        for k in range(j + 1, N):
            feedback[k * m:(k + 1) * m, j * n:(j + 1) * n] = gains[k] @ T
            T = (problem.As[k] + problem.Bs[k] @ gains[k]) @ T
    offsets = np.array(u_ref, float)
    mu = (np.asarray(x0, float) if x0 is not None else 0.0) - np.asarray(x_ref0, float)
    X = None if x0 is not None else np.zeros((N * m, n))
    T = np.eye(n)                          # maps x_0 to delta_k
    for k in range(N):
        M = problem.As[k] + problem.Bs[k] @ gains[k]
        offsets[k] += gains[k] @ mu
        mu = M @ mu - drift[k]
        if X is not None:
            X[k * m:(k + 1) * m] = gains[k] @ T
            T = M @ T
    return Policy(offsets, feedback, X)


@dataclass
class _Search:
    """The optimizer's common draws (normals, their innovations E and initial states X0) and the best policy
    found on them."""

    problem: Problem
    start: InitialState
    draws: Draws
    E: np.ndarray
    X0: np.ndarray
    best: Policy
    hits: int
    evaluations: int = 0

    def score(self, policy: Policy) -> int:
        self.evaluations += 1
        return int(_hits(_loop(self.problem), self.start, policy, self.draws)[0].sum())

    def consider(self, policy: Policy, hits: int) -> None:
        if hits > self.hits:
            self.best, self.hits = policy, hits


def _pattern(search: _Search, policy: Policy, hits: int, half: np.ndarray, centre: np.ndarray,
             deadline: float) -> tuple[Policy, int]:
    """Coordinate pattern search on the offsets for fixed feedback (the count is piecewise constant), each
    offset kept within the input box's centre +- ``_OFFSET_RANGE`` half-widths."""
    d = policy.offsets
    lo = np.tile(centre - _OFFSET_RANGE * half, d.shape[0])
    hi = np.tile(centre + _OFFSET_RANGE * half, d.shape[0])

    def within(trial: np.ndarray, i: int) -> np.ndarray:
        trial[i] = np.clip(trial[i], lo[i], hi[i])
        return trial

    def score(flat: np.ndarray) -> float:
        return search.score(dataclasses.replace(policy, offsets=flat.reshape(d.shape)))

    offsets, best, _ = pattern_search(d, score, hits, np.tile(half, (d.shape[0], 1)), within, _HALVINGS, deadline)
    return dataclasses.replace(policy, offsets=offsets), int(best)


def _ascent(search: _Search, policy: Policy, centre: np.ndarray, half: np.ndarray, deadline: float,
            max_iter: int) -> Policy:
    """L-BFGS on a smoothed saturated-loop objective over the full (d, K) (box input sets).

    log mean_s prod_i sigmoid(margin_si / h_i), with clipping replaced by the soft clip
    lo + h_u softplus((v - lo)/h_u) - h_u softplus((v - hi)/h_u); reverse-mode gradients
    through the loop (compiled: :func:`worker.engine.estimators.closedloop.smoothed`), K kept
    block strictly lower triangular by a mask.  From a belief the initial-state feedback X is a
    variable too, with the offsets taken at the mean (d' = d + X m: the bounds stay about the inputs
    there), on the trajectories whose x_0 lies in K_0 (the others fail whatever the policy).
    """
    problem = search.problem
    assert isinstance(problem.input_set, Box)
    belief = isinstance(search.start, Belief)
    inside = problem.initial_set.contains(search.X0) if belief and problem.initial_set is not None else \
        np.ones(search.X0.shape[0], bool)
    if not inside.any():
        return policy
    E, X0 = search.E[inside], search.X0[inside]
    mean = mean_of(search.start)
    loop = _loop(problem)
    N, n, m = problem.horizon, problem.n, problem.m
    S = E.shape[0]
    mask = np.kron(np.tril(np.ones((N, N)), -1), np.ones((m, n))).astype(bool)
    hu = _SOFT_INPUT * half
    sd = np.sqrt(np.einsum("snk,snk->nk", E - E.mean(0), E - E.mean(0)) / S)   # (N, n) innovation scale
    sd0 = X0.std(axis=0)                                                         # x_0's (zero for a point)
    h_rows = np.ones(loop.lo.shape)
    for k in range(N):
        C = loop.C[k, :loop.q[k]]
        spread = (sd[:k + 1] ** 2).sum(0) + sd0 ** 2
        h_rows[k, :loop.q[k]] = np.maximum(_SOFT_ROWS * np.sqrt((C ** 2) @ spread), 1e-12)
    nd, nK = N * m, int(mask.sum())

    def unpack(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        K = np.zeros((N * m, N * n))
        K[mask] = z[nd:nd + nK]
        X = z[nd + nK:].reshape(N * m, n) if belief else np.zeros((N * m, n))
        return z[:nd].reshape(N, m) - (X @ mean).reshape(N, m), K, X

    def neg(z: np.ndarray) -> tuple[float, np.ndarray]:
        if stop.past(deadline):
            raise _Stop
        d, K, X = unpack(z)
        value, gd, gK, gX = smoothed(loop, X0, d, K, X, E, hu, h_rows)
        grad = [gd.ravel(), gK[mask]]
        if belief:                   # d = d' - X m: X moves d too
            grad.append((gX - gd.reshape(-1, 1) * mean).ravel())
        return -value, -np.concatenate(grad)

    X_start = policy.x0_feedback if policy.x0_feedback is not None else np.zeros((N * m, n))
    z0 = np.concatenate([policy.offsets.ravel() + (X_start @ mean if belief else 0.0), policy.feedback[mask]]
                        + ([X_start.ravel()] if belief else []))
    bounds = ([(c - _OFFSET_RANGE * h, c + _OFFSET_RANGE * h) for c, h in zip(np.tile(centre, N), np.tile(half, N),
                                                                             strict=True)]
              + [(None, None)] * (z0.size - nd))
    best = z0
    try:
        best = minimize(neg, z0, jac=True, method="L-BFGS-B", bounds=bounds, options={"maxiter": max_iter}).x
    except _Stop:
        pass
    d, K, X = unpack(best)
    return Policy(d, K, X if belief else None)


class _Stop(Exception):
    pass


def _optimize(problem: Problem, start: InitialState, U: np.ndarray, draws: Draws, e_mean: np.ndarray,
              deadline: float) -> tuple[_Search, int, bool]:
    """(search state, open-loop hits on the same draws, timed out)."""
    base = open_loop(U, problem.n)
    search = _Search(problem, start, draws, innovations(problem, draws.Z), draws.initial_states(start), base, 0)
    ol_hits = search.score(base)
    search.hits = ol_hits
    centre, half = input_box(problem)
    Qs = state_weights(problem, nominal_trajectory(problem, mean_of(start), U, e_mean))
    R = np.diag(1.0 / half ** 2)
    belief = start if isinstance(start, Belief) else None
    scored = []
    for rho in _RHOS:
        pol = innovation_form(problem, lqr_gains(problem, Qs, rho * R), U, e_mean, belief)
        hits_ = search.score(pol)
        search.consider(pol, hits_)
        scored.append((hits_, float(rho), pol))
        if stop.past(deadline):
            return search, ol_hits, True
    hits_, _rho, first = max(scored, key=lambda t: t[0])
    if isinstance(problem.input_set, Box):
        pol = _ascent(search, first, centre, half, deadline, _ASCENT_ITERATIONS)
        search.consider(pol, search.score(pol))
    else:
        polished, h = _pattern(search, first, hits_, half, centre, deadline)
        search.consider(polished, h)
    return search, ol_hits, stop.past(deadline)


# --- certificates --------------------------------------------------------------------------------


def _stacked_rows(pre: Precomputed, problem: Problem, start: InitialState, policy: Policy,
                  d: Gaussian) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(mean, L, lo, hi): tube rows and unsaturated-input rows as ``mean + L z``, z ~ N(0, I).

    From a belief, z also holds x_0's normals z_0 (x_0 = m + R_0 z_0, the last columns of L): each row
    sees x_0 through the dynamics and through the policy's X x_0, and the rows of K_0 come first."""
    N, n = problem.horizon, problem.n
    Lw = d.sqrt()
    r = Lw.shape[1]
    G_hat = np.zeros((N * n, N * r))          # E = e_mean + G_hat z
    for k in range(N):
        G_hat[k * n:(k + 1) * n, k * r:(k + 1) * r] = problem.Fs[k] @ Lw
    e_mean = np.concatenate([problem.Fs[k] @ d.mean for k in range(N)])
    Gbar = np.zeros((N * n, N * n))           # X = ... + Gbar E
    for j in range(N):
        T = np.eye(n)
        for k in range(j, N):
            Gbar[k * n:(k + 1) * n, j * n:(j + 1) * n] = T
            if k + 1 < N:
                T = problem.As[k + 1] @ T
    C = np.zeros((pre.rows.lo.size, N * n))
    top = 0
    for k, st in enumerate(pre.steps):
        q = st.intervals.C.shape[0]
        C[top:top + q, k * n:(k + 1) * n] = st.intervals.C
        top += q
    Hbar = np.vstack([pre.mean_U[k] for k in range(N)])
    K = policy.feedback
    x0, root = _start(start)
    X = policy.x0_feedback if policy.x0_feedback is not None else np.zeros((N * problem.m, n))
    toX = C @ (Hbar @ K + Gbar)
    inputs = policy.offsets.ravel() + X @ x0           # the inputs' part that the noise does not move
    tube_mean = pre.rows.x0_map @ x0 + pre.rows.U_map @ inputs + toX @ e_mean
    s = problem.input_set
    Iu = intervals_of(s)
    In = np.kron(np.eye(N), Iu.C)
    in_mean = In @ (inputs + K @ e_mean)
    mean = np.concatenate([tube_mean, in_mean])
    L = np.hstack([np.vstack([toX @ G_hat, In @ K @ G_hat]),
                   np.vstack([(pre.rows.x0_map + pre.rows.U_map @ X) @ root, In @ X @ root])])
    lo = np.concatenate([pre.rows.lo, np.tile(Iu.lo, N)])
    hi = np.concatenate([pre.rows.hi, np.tile(Iu.hi, N)])
    if isinstance(start, Belief) and problem.initial_set is not None:      # x_0 in K_0
        iv = intervals_of(problem.initial_set)
        mean = np.concatenate([iv.C @ x0, mean])
        L = np.vstack([np.hstack([np.zeros((iv.C.shape[0], N * r)), iv.C @ root]), L])
        lo, hi = np.concatenate([iv.lo, lo]), np.concatenate([iv.hi, hi])
    return mean, L, lo, hi


def joint_bound(pre: Precomputed, problem: Problem, start: InitialState, policy: Policy, options: Options,
                deadline: float) -> tuple[float, float, float, int] | None:
    """Certified P(tube kept and no input saturated): (lower bound, estimate, std error, samples),
    or None when there are too many rows for the prioritized estimator.

    Rows with zero variance are checked exactly here; the rest usually have a singular covariance
    (more rows than noise dimensions), which the prioritized factorization turns into exact
    checks on the rows that depend on earlier ones (:func:`worker.engine.estimators.dense.factor_rows`).
    """
    d = problem.system.disturbance
    assert isinstance(d, Gaussian)
    mean, L, lo, hi = _stacked_rows(pre, problem, start, policy, d)
    sd = np.linalg.norm(L, axis=1)
    det = sd <= 1e-12 * (1.0 + np.abs(mean))
    if np.any(det & ((mean < lo) | (mean > hi))):
        return 0.0, 0.0, 0.0, 0
    keep = ~det & (np.isfinite(lo) | np.isfinite(hi))
    R = int(keep.sum())
    if R == 0:
        return 1.0, 1.0, 0.0, 0
    if R > MAX_ROWS:
        return None
    mean, L, lo, hi = mean[keep], L[keep], lo[keep], hi[keep]
    factor = factor_rows(L @ L.T, lo - mean, hi - mean, np.zeros(0))
    points = Points(dataclasses.replace(options, seed=options.seed ^ _JOINT_SEED))
    joint = Integrand(factor.dims, R, lambda pts, normals: weights(factor, pts, normals))
    est, bound, _, _ = certify_estimator(joint, points, options, deadline, held_bytes(pre))
    return bound, est.value, est.std_error, est.samples


def _cert_samples(p_hat: float, options: Options, confidence: float) -> int:
    """Trajectories for a Clopper-Pearson margin of about ``options.tolerance`` at ``p_hat``."""
    z = float(norm.ppf(confidence))
    tol = options.tolerance
    need = max(z * z * p_hat * (1.0 - p_hat) / tol ** 2, np.log(1.0 / (1.0 - confidence)) / tol)
    return int(np.clip(np.ceil(need), _MIN_CERT, _MAX_CERT))


def _saturated_bound(problem: Problem, start: InitialState, policy: Given, options: Options, confidence: float,
                     p_hat: float, per_sample: float, deadline: float, index: int) -> tuple[float, float, int, bool]:
    """(Clopper-Pearson bound, estimate, trajectories, timed out) on fresh draws."""
    need = _cert_samples(p_hat, options, confidence)
    budget = max(deadline - time.perf_counter(), 0.0) / max(per_sample, 1e-9)
    n = int(min(need, max(_MIN_CERT, budget)))
    rng = np.random.default_rng(np.random.SeedSequence([options.seed, _SAT_STREAM, index]))
    hits, n = _count(problem, start, policy, n, rng, deadline)
    return clopper_pearson_lower(hits, n, confidence), hits / n, n, n < need


# --- the method ----------------------------------------------------------------------------------


def _one(problem: Problem, pre: Precomputed, start: InitialState, options: Options, deadline: float,
         index: int) -> QueryResult:
    t_start = time.perf_counter()
    budget = max(deadline - t_start, 0.0)
    sub = dataclasses.replace(options, time_limit_s=max(_FTBU_SHARE * budget, 1e-3), mc_samples=0)
    ol = solve_open_loop(problem, [start], sub)[0][0]
    if ol.input_sequence is None or np.size(ol.input_sequence) == 0:   # its share of the time ran out first
        ol.message = "no open-loop plan within this initial state's share of the time limit"
        return ol
    U = np.asarray(ol.input_sequence, float)
    ol.policy = open_loop(U, problem.n).as_dict(problem)
    ol.message = f"open-loop FTBU plan (K = 0), certificate: {ol.bound_source}"
    ol.bound_source = "joint"
    ol.input_sequence = None
    if ol.status == "infeasible":
        return ol
    d = problem.system.disturbance
    assert isinstance(d, Gaussian)
    e_mean = np.array([problem.Fs[k] @ d.mean for k in range(problem.horizon)])
    Z = draw_normals(problem, np.random.default_rng(np.random.SeedSequence([options.seed, _OPT_STREAM])),
                     _OPT_SAMPLES, start)
    search, ol_hits, timed_out = _optimize(problem, start, U, Z, e_mean,
                                           t_start + (_FTBU_SHARE + _SEARCH_SHARE) * budget)
    # decide on fresh draws (still the optimizer's side: the certificates draw their own)
    Z = draw_normals(problem, np.random.default_rng(np.random.SeedSequence([options.seed, _VAL_STREAM])),
                     VAL_SAMPLES, start)
    hit_ol = simulate(problem, start, open_loop(U, problem.n), Z)[0]
    t0 = time.perf_counter()
    hit_fb, hit_joint = simulate(problem, start, search.best, Z)
    per_sample = (time.perf_counter() - t0) / VAL_SAMPLES
    diff = hit_fb.astype(float) - hit_ol
    p_ol, p_sat, p_joint = float(hit_ol.mean()), float(hit_fb.mean()), float(hit_joint.mean())
    noise = 3.0 * max(float(diff.std()), 1.0 / VAL_SAMPLES) / np.sqrt(VAL_SAMPLES)
    # the open loop's own certificate is about p_ol, so feedback must beat that, not just p_ol's noise
    pred_sat, pred_joint = _predicted(options, p_sat, p_joint, per_sample, deadline)
    if max(pred_sat, pred_joint) - p_ol <= noise:
        ol.iterations = search.evaluations
        ol.message += (f"; feedback did not beat it by enough on the optimizer's draws "
                       f"({p_sat:.4f} vs {p_ol:.4f})")
        if timed_out:
            ol.status = "time_limit"
        ol.solve_s = time.perf_counter() - t_start
        return ol
    policy = search.best
    cert = _certify(pre, problem, start, policy, policy, options, deadline, index, p_sat, pred_sat, pred_joint,
                    noise, per_sample)
    return QueryResult(x0=mean_of(start).tolist(), status="time_limit" if (timed_out or cert.timed_out) else "optimal",
                       lower_bound=cert.lower, estimate=cert.estimate, std_error=cert.std_error,
                       bound_source=cert.source, chance_bound=ol.chance_bound, samples=cert.samples,
                       iterations=search.evaluations, policy=policy.as_dict(problem),
                       message=f"open-loop certified {ol.lower_bound:.6g}; feedback on the optimizer's draws "
                               f"{p_sat:.4f} vs open loop {p_ol:.4f}{cert.split}",
                       solve_s=time.perf_counter() - t_start)


def _predicted(options: Options, p_sat: float, p_joint: float, per_sample: float,
               deadline: float) -> tuple[float, float]:
    """Predicted certified values of the saturated (at the sample size it will get, half the risk)
    and the joint certificate, from pilot estimates of their probabilities."""
    alpha = 1.0 - options.confidence
    room = max(deadline - time.perf_counter(), 0.0) / max(per_sample, 1e-9)
    n_pred = min(_cert_samples(p_sat, options, 1.0 - alpha / 2), max(_MIN_CERT, room))
    cp_margin = float(norm.ppf(1.0 - alpha / 2)) * np.sqrt(max(p_sat * (1.0 - p_sat), 1.0 / n_pred) / n_pred)
    return p_sat - cp_margin, p_joint - options.tolerance


@dataclass(frozen=True)
class _Certificate:
    lower: float
    estimate: float
    std_error: float
    samples: int
    source: str
    timed_out: bool
    split: str              # a note for the message when both certificates ran


def _certify(pre: Precomputed, problem: Problem, start: InitialState, policy: Policy, flown: Given, options: Options,
             deadline: float, index: int, p_sat: float, pred_sat: float, pred_joint: float, noise: float,
             per_sample: float) -> _Certificate:
    """The certificates worth running (decided from the pilot's predictions alone), on fresh samples:
    the joint event of ``policy`` (the innovation form) and/or the saturated Monte Carlo of ``flown``
    (the loop as it runs); both: each at half the risk, the larger reported."""
    use_sat = pred_sat + noise >= pred_joint
    use_joint = pred_joint + noise >= pred_sat
    alpha = 1.0 - options.confidence
    conf = 1.0 - alpha / 2 if (use_sat and use_joint) else options.confidence
    half = dataclasses.replace(options, confidence=conf)
    candidates: list[tuple[float, float, float, int, str]] = []
    timed_out = False
    if use_joint:
        share = 0.5 if use_sat else 1.0
        jb = joint_bound(pre, problem, start, policy, half,
                         time.perf_counter() + share * max(deadline - time.perf_counter(), 0.0))
        if jb is not None:
            candidates.append((jb[0], jb[1], jb[2], jb[3], "joint"))
        elif not use_sat:          # too many rows: fall back on simulation at full confidence
            use_sat, conf = True, options.confidence
    if use_sat:
        lb, est, n, timed_out = _saturated_bound(problem, start, flown, options, conf, p_sat, per_sample, deadline,
                                                 index)
        candidates.append((lb, est, float(np.sqrt(est * (1.0 - est) / n)), n, "saturated_mc"))
    lower, est_v, se, samples, source = max(candidates, key=lambda c: c[0])
    split = " (both certificates computed: each at half the risk)" if len(candidates) > 1 else ""
    return _Certificate(lower, est_v, se, samples, source, timed_out, split)


def _given(problem: Problem, pre: Precomputed, start: InitialState, given: Given, options: Options, deadline: float,
           index: int) -> QueryResult:
    """Certify a given policy: a pilot on its own stream decides which certificates run, then
    :func:`_certify` on fresh samples.  The answer's policy is the innovation form (for a tracking
    controller: of its unsaturated law, the loops agree wherever no input saturates)."""
    t_start = time.perf_counter()
    policy = given.innovation_form(problem, start) if isinstance(given, Tracking) else given
    x0 = mean_of(start)
    if (not isinstance(start, Belief) and problem.initial_set is not None
            and not bool(problem.initial_set.contains(x0))):
        return QueryResult(x0=x0.tolist(), status="infeasible", lower_bound=0.0, estimate=0.0, std_error=0.0,
                           bound_source="joint", samples=0, policy=policy.as_dict(problem),
                           message="x0 lies outside the safe set: the probability is 0 for every policy")
    Z = draw_normals(problem, np.random.default_rng(np.random.SeedSequence([options.seed, _VAL_STREAM, index])),
                     VAL_SAMPLES, start)
    t0 = time.perf_counter()
    hit, free = simulate(problem, start, given, Z)
    per_sample = (time.perf_counter() - t0) / VAL_SAMPLES
    p_sat, p_joint = float(hit.mean()), float(free.mean())
    noise = 3.0 * max(float((hit.astype(float) - free).std()), 1.0 / VAL_SAMPLES) / np.sqrt(VAL_SAMPLES)
    pred_sat, pred_joint = _predicted(options, p_sat, p_joint, per_sample, deadline)
    cert = _certify(pre, problem, start, policy, given, options, deadline, index, p_sat, pred_sat, pred_joint, noise,
                    per_sample)
    form = "tracking controller (state feedback, saturated as flown)" if isinstance(given, Tracking) else \
        "innovation-form policy"
    return QueryResult(x0=x0.tolist(), status="time_limit" if cert.timed_out else "checked",
                       lower_bound=cert.lower, estimate=cert.estimate, std_error=cert.std_error,
                       bound_source=cert.source, samples=cert.samples, policy=policy.as_dict(problem),
                       message=f"given {form}: pilot {p_sat:.4f} saturated, {p_joint:.4f} without saturation"
                               f"{cert.split}",
                       solve_s=time.perf_counter() - t_start)


def solve_affine(problem: Problem, x0s: list[InitialState], options: Options,
                 progress: Callable[[float], None] | None = None,
                 policy: Given | None = None) -> tuple[list[QueryResult], bool, float]:
    """Affine disturbance-feedback policies and their certified bounds for a batch of initial states
    (points or Gaussian beliefs; ``policy``: certify that one instead of optimizing)."""
    _centre(problem)
    start = time.perf_counter()
    pre, hit = cached_precompute(problem)
    pre_s = 0.0 if hit else pre.seconds
    if policy is None:
        results = run_batch(problem, x0s, options, start,
                            lambda i, x0, deadline: _one(problem, pre, x0, options, deadline, i), progress)
    else:
        given = policy
        results = run_batch(problem, x0s, options, start,
                            lambda i, x0, deadline: _given(problem, pre, x0, given, options, deadline, i), progress)
    if options.mc_samples > 0:
        for x0, res in zip(x0s, results, strict=True):
            pol = res.policy
            assert pol is not None
            flown = policy or Policy.from_dict(pol)
            mc = closed_loop_monte_carlo(problem, x0, flown, options.mc_samples, seed=options.seed + 7,
                                         deadline=start + options.time_limit_s)
            res.mc_estimate, res.mc_std_error = mc.probability, mc.std_error
            if mc.samples < options.mc_samples:
                res.message = (f"{res.message or ''}; the Monte Carlo check stopped at the time limit after "
                               f"{mc.samples} of {options.mc_samples} trajectories").lstrip("; ")
    return results, hit, pre_s
