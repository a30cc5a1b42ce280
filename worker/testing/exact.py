"""Exact reach-avoid probabilities, computed without the engine's estimators.

1-D chains ``x_{k+1} = a x_k + b u_k + w_k`` with interval tubes: the
(unnormalized) density of x_k restricted to the tube so far is propagated on
Gauss-Legendre nodes, ``f_{k+1}(y) = int_{lo_k}^{hi_k} f_k(x) p(y - a x - b u_k) dx``,
and the probability is the mass of the last density.  Accuracy for densities
that are not smooth (Laplace's kink, uniform's jumps) comes from splitting the
intervals at every point where the integrand is not smooth: each density is
kept on panels whose edges are the tube edges and the images ``a e + b u + kappa``
of earlier edges ``e`` under every kink ``kappa`` of ``p``; inside a panel it is
analytic, so Gauss-Legendre converges geometrically (``test_exact`` checks
~1e-12 by doubling the nodes).  When the kernel has kinks the integral for each
node is also split where ``y - a x - b u`` crosses a kink, with the density
evaluated off its nodes by barycentric interpolation inside its panel.

Decoupled n-D systems (diagonal A, B, noise, boxes) are products of 1-D truths.
Only scipy's densities are used here; the engine builds the problems only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from worker import Box, Gaussian, Laplace, Polytope, Problem, StudentT, System, Uniform
from worker.engine.methods import DEFAULT

__all__ = ["Noise", "gaussian", "laplace", "uniform", "student_t", "tube_probability", "belief_probability",
           "tracking_1d", "Decoupled"]


@dataclass(frozen=True)
class Noise:
    """A 1-D disturbance density, the points where it is not smooth, and its engine twin."""

    pdf: Callable[[np.ndarray], np.ndarray]
    kinks: tuple[float, ...]
    scale: float                    # a typical width (sets the panel size)
    spec: tuple[str, tuple[float, ...]]   # (engine type, parameters) for n-D engine problems


def gaussian(mean: float, std: float) -> Noise:
    """N(mean, std^2); std = 0 is a noise-free coordinate (a constant shift, :meth:`Decoupled.coordinate`)."""
    pdf = stats.norm(mean, std).pdf if std > 0 else (lambda x: np.zeros_like(x))
    return Noise(pdf, (), std, ("gaussian", (mean, std)))


def laplace(mean: float, scale: float) -> Noise:
    return Noise(stats.laplace(mean, scale).pdf, (mean,), scale, ("laplace", (mean, scale)))


def uniform(lower: float, upper: float) -> Noise:
    d = stats.uniform(lower, upper - lower)
    return Noise(d.pdf, (lower, upper), (upper - lower) / 2, ("uniform", (lower, upper)))


def student_t(mean: float, scale: float, dof: float) -> Noise:
    """The engine's ``StudentT(mean, scale, dof)`` in 1-D: ``scale`` is the squared spread."""
    return Noise(stats.t(dof, mean, np.sqrt(scale)).pdf, (), np.sqrt(scale), ("student_t", (mean, scale, dof)))


def _engine_disturbance(noises: Sequence[Noise]) -> Gaussian | Laplace | Uniform | StudentT:
    kinds = {nz.spec[0] for nz in noises}
    if len(kinds) != 1:
        raise ValueError("one disturbance type for every coordinate")
    kind = kinds.pop()
    p = np.array([nz.spec[1] for nz in noises])
    if kind == "gaussian":
        return Gaussian(p[:, 0], np.diag(p[:, 1] ** 2))
    if kind == "laplace":
        return Laplace(p[:, 0], p[:, 1])
    if kind == "uniform":
        return Uniform(p[:, 0], p[:, 1])
    if len(noises) != 1:
        raise ValueError("the engine's Student t is multivariate (coupled coordinates): 1-D only")
    return StudentT(p[:, 0], np.diag(p[:, 1]), p[0, 2])


@dataclass(frozen=True)
class _Panels:
    """A density on panels: edges (M+1,), nodes and weights (M, q), values at the nodes (M, q)."""

    edges: np.ndarray
    nodes: np.ndarray
    weights: np.ndarray
    values: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def _legendre(q: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [-1, 1] and their barycentric weights."""
    t, w = np.polynomial.legendre.leggauss(q)
    bary = (-1.0) ** np.arange(q) * np.sqrt((1.0 - t * t) * w)
    return t, w, bary


def _panels(lo: float, hi: float, cuts: np.ndarray, width: float, q: int) -> _Panels:
    """Panels of [lo, hi]: edges at the cuts inside it, each panel split to at most ``width``."""
    tol = 1e-13 * max(1.0, hi - lo)
    raw = [lo]
    for c in np.sort(cuts[(cuts > lo + tol) & (cuts < hi - tol)]):
        if c - raw[-1] > tol:
            raw.append(c)
    raw.append(hi)
    edges = [raw[0]]
    for left, right in zip(raw[:-1], raw[1:], strict=True):
        k = max(1, int(np.ceil((right - left) / width)))
        edges.extend(np.linspace(left, right, k + 1)[1:])
    e = np.asarray(edges)
    t, w, _ = _legendre(q)
    half = 0.5 * np.diff(e)[:, None]
    return _Panels(e, e[:-1, None] + half * (t + 1.0), half * w)


def _interpolate(src: _Panels, panel: np.ndarray, x: np.ndarray, bary: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Values of the density at points ``x`` lying in panels ``panel`` (same shapes)."""
    left, right = src.edges[panel], src.edges[panel + 1]
    s = 2.0 * (x - left) / (right - left) - 1.0          # reference coordinate in [-1, 1]
    d = s[..., None] - t
    hit = d == 0.0
    d = np.where(hit, 1.0, d)
    c = bary / d
    v = src.values[panel]
    out = (c * v).sum(-1) / c.sum(-1)
    exact = hit.any(-1)
    if exact.any():
        out = np.where(exact, (v * hit).sum(-1), out)
    return out


def _step(src: _Panels, dst: _Panels, a: float, shift: float, noise: Noise, q: int) -> np.ndarray:
    """Values at ``dst``'s nodes of y -> int f(x) p(y - a x - shift) dx, f given on ``src``.

    The plain node sum is exact wherever the kernel is smooth in x; in the (at most one per
    kink) panel where ``y - a x - shift`` crosses a kink, that panel's node sum is replaced by
    Gauss-Legendre on the pieces between the crossings.
    """
    y = dst.nodes.reshape(-1)
    mass = (src.weights * src.values).reshape(-1)
    xn = a * src.nodes.reshape(-1) + shift
    src_index = np.arange(xn.size).reshape(src.nodes.shape)
    out = np.concatenate([noise.pdf(y[i:i + 1024, None] - xn[None, :]) @ mass for i in range(0, y.size, 1024)])
    if noise.kinks:
        t, w, bary = _legendre(q)
        M = src.edges.size - 1
        xs = np.sort((y[:, None] - shift - np.asarray(noise.kinks)[None, :]) / a, axis=1)   # (Y, K)
        panel = np.searchsorted(src.edges, xs, side="right") - 1                          # (Y, K)
        valid = (panel >= 0) & (panel < M)
        valid[:, 1:] &= panel[:, 1:] != panel[:, :-1]          # a panel crossed twice is split once
        j = np.clip(panel, 0, M - 1)
        left, right = src.edges[j], src.edges[j + 1]                                       # (Y, K)
        cuts = np.clip(xs[:, None, :], left[..., None], right[..., None])                 # (Y, K, K)
        bounds = np.concatenate([left[..., None], cuts, right[..., None]], -1)
        half = 0.5 * np.diff(bounds, axis=-1)                                               # (Y, K, K+1)
        x = bounds[..., :-1, None] + half[..., None] * (t + 1.0)                            # (Y, K, K+1, q)
        jj = np.broadcast_to(j[..., None, None], x.shape)
        f = _interpolate(src, jj, x, bary, t)
        split = (half[..., None] * w * f * noise.pdf(y[:, None, None, None] - a * x - shift)).sum(axis=(2, 3))
        # the same expression as the node sum above, so that a node at a jump cancels exactly
        stored = (src.weights[j] * src.values[j] * noise.pdf(y[:, None, None] - xn[src_index[j]])).sum(-1)
        out = out + np.where(valid, split - stored, 0.0).sum(1)
    return out.reshape(dst.nodes.shape)


def tube_probability(a: float, b: float, x0: float, us: Sequence[float], noise: Noise,
                     tube: Sequence[tuple[float, float]], nodes: int = 20, panel: float = 1.0) -> float:
    """P(x_k in [lo_k, hi_k] for k = 1..N) for ``x_{k+1} = a x_k + b u_k + w_k``, w_k iid ``noise``.

    ``nodes`` Gauss-Legendre nodes per panel; panels are at most ``panel * noise.scale`` wide.
    """
    width = panel * noise.scale
    kinks = np.asarray(noise.kinks, float)
    shift = b * us[0]
    lo, hi = tube[0]
    cur = _panels(lo, hi, a * x0 + shift + kinks, width, nodes)
    cur = _Panels(cur.edges, cur.nodes, cur.weights, noise.pdf(cur.nodes - a * x0 - shift))
    return _propagate(cur, a, b, us[1:], noise, tube[1:], nodes, width)


def belief_probability(a: float, b: float, mean: float, std: float, initial: tuple[float, float],
                       us: Sequence[float], noise: Noise, tube: Sequence[tuple[float, float]], nodes: int = 20,
                       panel: float = 1.0) -> float:
    """P(x_0 in ``initial`` and x_k in [lo_k, hi_k] for k = 1..N) for x_0 ~ N(mean, std^2) (DESIGN 5e):
    :func:`tube_probability` started from the Gaussian density restricted to ``initial``."""
    start = _panels(initial[0], initial[1], np.zeros(0), panel * min(noise.scale, std), nodes)
    start = _Panels(start.edges, start.nodes, start.weights, stats.norm(mean, std).pdf(start.nodes))
    return _propagate(start, a, b, us, noise, tube, nodes, panel * noise.scale)


def _propagate(cur: _Panels, a: float, b: float, us: Sequence[float], noise: Noise,
               tube: Sequence[tuple[float, float]], nodes: int, width: float) -> float:
    """The mass left after moving the density ``cur`` through the steps ``us`` and the sets ``tube``."""
    kinks = np.asarray(noise.kinks, float)
    for (lo, hi), u in zip(tube, us, strict=True):
        shift = b * u
        cuts = (a * cur.edges[:, None] + shift + kinks[None, :]).reshape(-1)
        nxt = _panels(lo, hi, cuts, width, nodes)
        cur = _Panels(nxt.edges, nxt.nodes, nxt.weights, _step(cur, nxt, a, shift, noise, nodes))
    return float((cur.weights * cur.values).sum())


@dataclass(frozen=True)
class Decoupled:
    """``x_{k+1} = diag(a) x_k + diag(b) u_k + w_k`` with independent coordinates, box sets.

    ``safe``/``target`` are (lo, hi) per coordinate; inputs live in [-u_max, u_max]^n.
    ``coupled_row`` adds, at every step, the row ``mean(x) <= max(hi) + 1``: redundant on the
    box (so the probability is unchanged) but not parallel to any box row, which makes the
    stacked row covariance singular and sends the engine down its time-ordered estimator.
    """

    a: np.ndarray
    b: np.ndarray
    noises: tuple[Noise, ...]
    safe: np.ndarray        # (n, 2)
    target: np.ndarray      # (n, 2)
    horizon: int
    u_max: float = 1.0
    coupled_row: bool = False

    @property
    def n(self) -> int:
        return self.a.size

    def _set(self, box: np.ndarray) -> Box | Polytope:
        if not self.coupled_row:
            return Box(box[:, 0], box[:, 1])
        n = self.n
        H = np.vstack([np.eye(n), -np.eye(n), np.full((1, n), 1.0 / n)])
        return Polytope(H, np.concatenate([box[:, 1], -box[:, 0], [box[:, 1].max() + 1.0]]))

    def problem(self) -> Problem:
        system = System(np.diag(self.a), np.diag(self.b), _engine_disturbance(self.noises))
        tube = (self._set(self.safe),) * (self.horizon - 1) + (self._set(self.target),)
        return Problem(system, self.horizon, Box(-self.u_max * np.ones(self.n), self.u_max * np.ones(self.n)),
                       tube, initial_set=Box(self.safe[:, 0], self.safe[:, 1]))

    def coordinate(self, i: int, x0: np.ndarray, U: np.ndarray, nodes: int = 20, panel: float = 1.0) -> float:
        tube = [tuple(self.safe[i])] * (self.horizon - 1) + [tuple(self.target[i])]
        if self.noises[i].scale == 0.0:          # a noise-free coordinate: its one trajectory stays in or not
            x, shift = float(x0[i]), self.noises[i].spec[1][0]
            for k, (lo, hi) in enumerate(tube):
                x = float(self.a[i]) * x + float(self.b[i]) * float(np.asarray(U)[k, i]) + shift
                if not lo <= x <= hi:
                    return 0.0
            return 1.0
        return tube_probability(float(self.a[i]), float(self.b[i]), float(x0[i]), list(np.asarray(U)[:, i]),
                                self.noises[i], tube, nodes, panel)

    def truth(self, x0: np.ndarray, U: np.ndarray, nodes: int = 20, panel: float = 1.0) -> float:
        """The exact probability of the plan ``U`` (N x n) from ``x0``: a product over coordinates."""
        x0 = np.asarray(x0, float)
        if np.any(x0 < self.safe[:, 0]) or np.any(x0 > self.safe[:, 1]):
            return 0.0
        return float(np.prod([self.coordinate(i, x0, U, nodes, panel) for i in range(self.n)]))

    def belief_truth(self, mean: np.ndarray, std: np.ndarray, U: np.ndarray, nodes: int = 20,
                     panel: float = 1.0) -> float:
        """The exact probability of the plan ``U`` from x0 ~ N(mean, diag(std^2)), x0 in the safe box
        included: a product over coordinates of :func:`belief_probability`."""
        tube = [tuple(self.safe[i]) for i in range(self.n)]
        return float(np.prod([belief_probability(
            float(self.a[i]), float(self.b[i]), float(mean[i]), float(std[i]), tube[i], list(np.asarray(U)[:, i]),
            self.noises[i], [tube[i]] * (self.horizon - 1) + [tuple(self.target[i])], nodes, panel)
            for i in range(self.n)]))


# --- coverage runs: the catalogue shared by tests/test_coverage.py and bench/certificate_coverage.py ---

def gaussian_case(n: int, std: tuple[float, float], target: float, coupled_row: bool = False,
                  seed: int = 5) -> tuple[Decoupled, np.ndarray, np.ndarray]:
    """A decoupled Gaussian system (N = 10, S = [-1, 1]^n, T = [-target, target]^n), an x0 and a given plan."""
    rng = np.random.default_rng(seed)
    case = Decoupled(rng.uniform(0.8, 1.0, n), rng.uniform(0.3, 0.6, n),
                     tuple(gaussian(0.0, s) for s in rng.uniform(*std, n)), np.tile([-1.0, 1.0], (n, 1)),
                     np.tile([-target, target], (n, 1)), 10, coupled_row=coupled_row)
    return case, rng.uniform(-0.3, 0.3, n), rng.uniform(-0.1, 0.1, (10, n))


@dataclass(frozen=True)
class GaussianStart:
    """An uncertain initial state x0 ~ N(mean, diag(std^2)) for :func:`coverage` (a belief query)."""

    mean: np.ndarray
    std: np.ndarray


def belief_case(seed: int = 5) -> tuple[Decoupled, GaussianStart, np.ndarray]:
    """:func:`gaussian_case` (n = 3) from a Gaussian belief whose spreads (0.05-0.2) leave some mass outside S."""
    case, x0, U = gaussian_case(3, (0.1, 0.15), 0.5, seed=seed)
    return case, GaussianStart(x0, np.random.default_rng(seed + 1).uniform(0.05, 0.2, 3)), U


def noise_free_case(seed: int = 5) -> tuple[Decoupled, np.ndarray, np.ndarray]:
    """A decoupled 3-D Gaussian system whose last coordinate has no noise (its rows are exact checks that
    the given plan passes), an x0 and the plan."""
    case, x0, U = gaussian_case(3, (0.1, 0.15), 0.5, seed=seed)
    case = Decoupled(case.a, case.b, case.noises[:2] + (gaussian(0.0, 0.0),), case.safe, case.target,
                     case.horizon)
    return case, x0, U


def scalar_case(noise: Noise, a: float = 1.0, horizon: int = 6) -> tuple[Decoupled, np.ndarray, np.ndarray]:
    """A 1-D chain (S = [-1, 1], T = [-0.5, 0.5]) with any noise, an x0 and a given plan.

    a = 1 keeps the panel count of a uniform noise polynomial in N (for a != 1 the kink
    images ``a e + b u +- h`` do not coincide and the count grows geometrically).
    """
    case = Decoupled(np.array([a]), np.array([0.5]), (noise,), np.array([[-1.0, 1.0]]), np.array([[-0.5, 0.5]]),
                     horizon)
    return case, np.array([0.2]), np.array([[0.3, -0.2, 0.1, 0.5, -0.4, 0.0, 0.2, -0.1, 0.3, 0.05][:horizon]]).T


def allowed(seeds: int, confidence: float, level: float = 1e-3) -> int:
    """The most violations consistent with the nominal rate 1 - confidence: P(Bin >= k) > level."""
    return int(stats.binom.ppf(1.0 - level, seeds, 1.0 - confidence))


@dataclass
class Coverage:
    violations: int
    seeds: int
    limit: int
    median_s: float
    sources: set[str]
    close: int = 0          # bounds within 0.01 of the truth
    estimates_above: int = 0   # estimates above the truth (about half: the margin, not a bias, keeps bounds below)

    @property
    def passed(self) -> bool:
        return self.violations <= self.limit


def coverage(case: Decoupled, x0: np.ndarray | GaussianStart, U: np.ndarray | None, confidence: float, seeds: int,
             method: str = DEFAULT, options: dict[str, float] | None = None, stop_s: float | None = None) -> Coverage:
    """Violations (``lower_bound`` above the exact probability of the returned plan) over seeds; a
    :class:`GaussianStart` asks with a belief and compares with :meth:`Decoupled.belief_truth`.  With
    ``stop_s`` each query runs under a task deadline that many seconds from its start, as in a worker
    (:func:`worker.engine.support.stop.begin`): a computation sized for longer is cut there."""
    import time

    from worker import Options, solve
    from worker.engine.methods import get
    from worker.engine.model.belief import Belief
    from worker.engine.support import stop
    problem = case.problem()
    reads = get(method).options
    start: np.ndarray | Belief = x0
    truth: Callable[[np.ndarray], float] = lambda plan: case.truth(x0, plan)     # noqa: E731
    if isinstance(x0, GaussianStart):
        belief = x0
        start = Belief(belief.mean, np.diag(belief.std ** 2))
        truth = lambda plan: case.belief_truth(belief.mean, belief.std, plan)   # noqa: E731
    close = 0
    truths: dict[bytes, float] = {}
    violations, times, sources = 0, [], set()
    for s in range(seeds):
        t0 = time.perf_counter()
        o = Options(seed=s, **({"confidence": confidence} if "confidence" in reads else {}))   # Boole's is exact
        for k, v in (options or {}).items():
            setattr(o, k, v)
        stop.begin(stop_s)
        try:
            r = solve(problem, start, method, o, input_sequence=U).results[0]
        finally:
            stop.end()
        times.append(time.perf_counter() - t0)
        plan = np.asarray(r.input_sequence, float)
        key = plan.tobytes()
        if key not in truths:
            truths[key] = truth(plan)
        violations += int(float(r.lower_bound or 0.0) > truths[key])
        close += int(abs(float(r.lower_bound or 0.0) - truths[key]) <= 0.01)
        sources.add(str(r.bound_source))
    return Coverage(violations, seeds, allowed(seeds, confidence), float(np.median(times)), sources, close)


# --- a 1-D closed loop: the affine policies' exact truth ---------------------------------------------

LOOP_SIGMA, LOOP_SAFE, LOOP_TARGET, LOOP_X0 = 0.4, 1.0, 0.25, 0.3


def closed_loop_problem(u_max: float = 0.5) -> Problem:
    """``x_{k+1} = x_k + u_k + w_k``, w ~ N(0, 0.4^2), N = 3, |u| <= u_max, |x_1|, |x_2| <= 1, |x_3| <= 0.25."""
    system = System([[1.0]], [[1.0]], Gaussian(np.zeros(1), np.array([[LOOP_SIGMA ** 2]])))
    return Problem.reach_avoid(system, 3, Box([-u_max], [u_max]), Box([-LOOP_SAFE], [LOOP_SAFE]),
                               Box([-LOOP_TARGET], [LOOP_TARGET]))


def closed_loop_1d(offsets: np.ndarray, K: np.ndarray, joint: bool = False, u_max: float = 0.5,
                   x0: float | GaussianStart = LOOP_X0, nodes: int = 160, x0_feedback: np.ndarray | None = None,
                   x0_nodes: int = 16) -> float:
    """The exact probability of the saturated policy ``u_k = clip(d_k + X_k x_0 + sum_j K_kj e_j)`` on
    :func:`closed_loop_problem` from ``x0``: Gauss-Legendre over (x_1, x_2) with the policy in the loop
    (e_0, e_1 are functions of x_1, x_2) and the normal cdf for x_3.  ``joint`` also asks the
    unsaturated inputs to lie in [-u_max, u_max] (the joint event of the affine certificate).

    From a belief x_0 ~ N(mean, std^2) (a :class:`GaussianStart`), x_0 in [-1, 1] included: that
    value integrated against the density of x_0 on panels of at most its std split where u_0 saturates
    (``x0_nodes`` Gauss-Legendre nodes each); ``x0_feedback`` (3 x 1) is X."""
    X = np.zeros(3) if x0_feedback is None else np.asarray(x0_feedback, float).reshape(3)
    if not isinstance(x0, GaussianStart):
        return float(_closed_loop_values(offsets, K, X, joint, u_max, np.array([float(x0)]), nodes)[0])
    m, sd = float(x0.mean[0]), float(x0.std[0])
    cuts = np.array([(c - offsets[0, 0]) / X[0] for c in (-u_max, u_max)]) if X[0] != 0 else np.zeros(0)
    pan = _panels(-LOOP_SAFE, LOOP_SAFE, cuts, sd, x0_nodes)
    xs, ws = pan.nodes.ravel(), pan.weights.ravel()
    values = np.concatenate([_closed_loop_values(offsets, K, X, joint, u_max, xs[i:i + 8], nodes)
                             for i in range(0, xs.size, 8)])
    return float((ws * stats.norm.pdf(xs, m, sd)) @ values)


def _closed_loop_values(offsets: np.ndarray, K: np.ndarray, X: np.ndarray, joint: bool, u_max: float,
                        x0: np.ndarray, nodes: int) -> np.ndarray:
    """:func:`closed_loop_1d` from each point of ``x0`` (P,): Gauss-Legendre over (x_1, x_2), arrays (P, Q, Q)."""
    from numpy.polynomial.legendre import leggauss
    norm = stats.norm
    t, wts = leggauss(nodes)
    x1, w1 = LOOP_SAFE * t, LOOP_SAFE * wts
    a = x0[:, None, None]
    d0 = offsets[0, 0] + X[0] * a
    u0 = np.clip(d0, -u_max, u_max)
    e0 = x1[None, :, None] - a - u0                                     # (P, Q, 1): x_1 on axis 1
    v1 = offsets[1, 0] + X[1] * a + K[1, 0] * e0
    u1 = np.clip(v1, -u_max, u_max)
    e1 = x1[None, None, :] - x1[None, :, None] - u1                     # (P, Q, Q): x_2 on axis 2
    v2 = offsets[2, 0] + X[2] * a + K[2, 0] * e0 + K[2, 1] * e1
    u2 = np.clip(v2, -u_max, u_max)
    m3 = x1[None, None, :] + u2
    s = LOOP_SIGMA
    p3 = norm.cdf((LOOP_TARGET - m3) / s) - norm.cdf((-LOOP_TARGET - m3) / s)
    integrand = norm.pdf(e0 / s) / s * norm.pdf(e1 / s) / s * p3
    if joint:
        integrand = integrand * ((np.abs(d0) <= u_max) & (np.abs(v1) <= u_max) & (np.abs(v2) <= u_max))
    return np.einsum("q,pqr,r->p", w1, integrand, w1)


LOOP_BELIEF = GaussianStart(np.array([LOOP_X0]), np.array([0.2]))
"""An uncertain initial state for the 1-D closed loop: x0 ~ N(0.3, 0.2^2) (all but 0.04% of it inside [-1, 1])."""


def affine_coverage(u_max: float, confidence: float, seeds: int, start: GaussianStart | None = None,
                    tolerance: float = 0.01) -> Coverage:
    """Violations of method ``affine`` on :func:`closed_loop_problem`: a ``lower_bound`` above the exact
    probability (:func:`closed_loop_1d`) of the returned saturated policy.  u_max = 5: inputs never
    saturate and both certificates run (each at half the risk); u_max = 0.5: the saturated loop's alone.
    ``start``: from that belief instead of the point LOOP_X0 (the policy's initial-state feedback included)."""
    import time

    from worker import Options, solve
    from worker.engine.methods.affine import METHOD
    from worker.engine.model.belief import Belief
    problem = closed_loop_problem(u_max)
    x0: list[Any] = [LOOP_X0] if start is None else [Belief(start.mean, np.diag(start.std ** 2))]
    violations, close, times, sources = 0, 0, [], set()
    for s in range(seeds):
        t0 = time.perf_counter()
        r = solve(problem, x0, METHOD.name, Options(seed=s, confidence=confidence, tolerance=tolerance)).results[0]
        times.append(time.perf_counter() - t0)
        assert r.policy is not None
        truth = closed_loop_1d(np.array(r.policy["offsets"]), np.array(r.policy["feedback"]), u_max=u_max,
                               x0=LOOP_X0 if start is None else start, x0_feedback=r.policy["x0_feedback"])
        violations += int(float(r.lower_bound or 0.0) > truth)
        close += int(abs(float(r.lower_bound or 0.0) - truth) <= 0.01)
        sources.add(str(r.bound_source))
    return Coverage(violations, seeds, allowed(seeds, confidence), float(np.median(times)), sources, close)


def tracking_1d(a: float, b: float, sigma: float, u_max: float, safe: float, target: float, u_ref: np.ndarray,
                x_ref: np.ndarray, gain: np.ndarray, start: float | GaussianStart, nodes: int = 24) -> float:
    """P(|x_k| <= safe for 0 < k < N, |x_N| <= target; from a belief also |x_0| <= safe) for the tracking loop
    ``x_{k+1} = a x_k + b clip(u_ref_k + g_k (x_k - r_k), -u_max, u_max) + w_k``, w_k ~ N(0, sigma^2), from the
    point ``start`` or x_0 ~ N(start.mean, start.std^2).

    The sub-density of x_k on the safe interval is propagated on Gauss-Legendre panels (at most sigma
    wide; x_0's at most its std) split where the input saturates, so the integrand is analytic on each,
    and the last step is the normal cdf.  u_max = inf: the linear loop (a Gaussian event)."""
    u_ref, x_ref, gain = (np.asarray(v, float).reshape(-1) for v in (u_ref, x_ref, gain))

    def kinks(k: int) -> np.ndarray:
        if gain[k] == 0 or not np.isfinite(u_max):
            return np.zeros(0)
        return np.array([x_ref[k] + (c - u_ref[k]) / gain[k] for c in (-u_max, u_max)])

    def mean_next(x: np.ndarray, k: int) -> np.ndarray:
        return a * x + b * np.clip(u_ref[k] + gain[k] * (x - x_ref[k]), -u_max, u_max)

    if isinstance(start, GaussianStart):
        m, sd = float(start.mean[0]), float(start.std[0])
        pan = _panels(-safe, safe, kinks(0), min(sigma, sd), nodes)
        x, w = pan.nodes.ravel(), pan.weights.ravel()
        f = stats.norm.pdf(x, m, sd)
    else:
        x, f, w = np.array([float(start)]), np.array([1.0]), np.array([1.0])     # a point mass at x0
    for k in range(1, len(u_ref)):
        pan = _panels(-safe, safe, kinks(k), sigma, nodes)
        y = pan.nodes.ravel()
        f = (stats.norm.pdf((y[:, None] - mean_next(x, k - 1)[None, :]) / sigma) / sigma) @ (w * f)
        x, w = y, pan.weights.ravel()
    mu = mean_next(x, len(u_ref) - 1)
    last = stats.norm.cdf((target - mu) / sigma) - stats.norm.cdf((-target - mu) / sigma)
    return float((w * f) @ last)


TRACK_SIGMA, TRACK_SAFE, TRACK_TARGET, TRACK_UMAX, TRACK_X0 = 0.25, 1.0, 0.5, 0.3, 0.6
TRACK_BELIEF = GaussianStart(np.array([TRACK_X0]), np.array([0.15]))
"""x0 ~ N(0.6, 0.15^2) for :func:`tracking_case` (0.4% of it beyond the safe edge at 1)."""


def tracking_case(gentle: bool, u_max: float = TRACK_UMAX) -> tuple[Problem, np.ndarray, np.ndarray, np.ndarray]:
    """A 1-D tracking loop with an exact truth (:func:`tracking_truth`): ``x_{k+1} = x_k + u_k + w_k``,
    w ~ N(0, 0.25^2), N = 5, |u| <= u_max (inf: the linear loop), |x_k| <= 1, |x_5| <= 0.5, and the
    controller u_k = clip(u_ref_k + g (x_k - x_ref_k)) with g = -0.2 (gentle, rarely saturating) or -0.9:
    (problem, u_ref, x_ref, gain), each of N rows."""
    system = System([[1.0]], [[1.0]], Gaussian(np.zeros(1), np.array([[TRACK_SIGMA ** 2]])))
    problem = Problem.reach_avoid(system, 5, Box([-u_max], [u_max]), Box([-TRACK_SAFE], [TRACK_SAFE]),
                                  Box([-TRACK_TARGET], [TRACK_TARGET]))
    return (problem, np.array([-0.2, -0.15, -0.1, 0.0, 0.0]), np.array([0.6, 0.4, 0.25, 0.15, 0.15]),
            np.full(5, -0.2 if gentle else -0.9))


def tracking_truth(gentle: bool, u_max: float = TRACK_UMAX, start: float | GaussianStart = TRACK_X0,
                   nodes: int = 24) -> float:
    """The exact probability of :func:`tracking_case`'s loop from ``start`` (:func:`tracking_1d`)."""
    _, u_ref, x_ref, gain = tracking_case(gentle, u_max)
    return tracking_1d(1.0, 1.0, TRACK_SIGMA, u_max, TRACK_SAFE, TRACK_TARGET, u_ref, x_ref, gain, start, nodes)


def tracking_coverage(gentle: bool, confidence: float, seeds: int, u_max: float = TRACK_UMAX,
                      start: GaussianStart | None = None, tolerance: float = 0.004) -> Coverage:
    """Violations of method ``affine`` certifying :func:`tracking_case`'s controller as given (``policy``), from
    TRACK_X0 or the belief ``start``: a ``lower_bound`` above :func:`tracking_truth`."""
    import time

    from worker import Options, solve
    from worker.engine.methods.affine import METHOD
    from worker.engine.model.belief import Belief
    from worker.engine.solvers.affine import Tracking
    problem, u_ref, x_ref, gain = tracking_case(gentle, u_max)
    policy = Tracking(u_ref[:, None], x_ref[:, None], gain[:, None, None])
    x0: Any = np.array([TRACK_X0]) if start is None else Belief(start.mean, np.diag(start.std ** 2))
    truth = tracking_truth(gentle, u_max, TRACK_X0 if start is None else start)
    c = Coverage(0, seeds, allowed(seeds, confidence), 0.0, set())
    times = []
    for s in range(seeds):
        t0 = time.perf_counter()
        r = solve(problem, x0, METHOD.name, Options(seed=s, confidence=confidence, tolerance=tolerance),
                  policy=policy).results[0]
        times.append(time.perf_counter() - t0)
        c.violations += int(float(r.lower_bound or 0.0) > truth)
        c.close += int(abs(float(r.lower_bound or 0.0) - truth) <= 0.01)
        c.estimates_above += int(float(r.estimate or 0.0) > truth)
        c.sources.add(str(r.bound_source))
    c.median_s = float(np.median(times))
    return c


def reach_case() -> Decoupled:
    """A decoupled 2-D system (N = 4, |u| <= 0.5, S = [-1, 1]^2, T = [-0.3, 0.3]^2) whose reach set at
    theta = 0.6 ends inside S on every ray (the vertices carry final certificates, not Boole's)."""
    return Decoupled(np.array([1.0, 1.0]), np.array([0.3, 0.3]), (gaussian(0.0, 0.1), gaussian(0.0, 0.12)),
                     np.tile([-1.0, 1.0], (2, 1)), np.tile([-0.3, 0.3], (2, 1)), 4, u_max=0.5)


@dataclass
class ReachCoverage:
    """Reach sets with any vertex above its truth (limit at the nominal 1 - c) and vertices above their
    truth (limit at the per-vertex rate (1 - c)/K)."""

    sets: Coverage
    vertices: Coverage


def reach_coverage(case: Decoupled, threshold: float, directions: int, confidence: float,
                   seeds: int) -> ReachCoverage:
    """Violations of method-``ftbu`` reach sets: a vertex whose ``lower_bound`` exceeds the exact
    probability of its plan from it (a product of 1-D values)."""
    import time

    from worker import Options
    from worker.engine import reach
    problem = case.problem()
    bad_sets = bad_vertices = total = close = close_sets = 0
    times: list[float] = []
    sources: set[str] = set()
    for s in range(seeds):
        t0 = time.perf_counter()
        rs = reach.reach_set(problem, threshold, directions=directions, method=DEFAULT,
                             options=Options(seed=s, confidence=confidence, tolerance=5e-3))
        times.append(time.perf_counter() - t0)
        truths = [case.truth(v.x0, v.input_sequence) for v in rs.vertices]
        above = [v.lower_bound > t for v, t in zip(rs.vertices, truths, strict=True)]
        bad_sets += any(above)
        bad_vertices += sum(above)
        total += len(above)
        near = [abs(v.lower_bound - t) <= 0.01 for v, t in zip(rs.vertices, truths, strict=True)]
        close += sum(near)
        close_sets += all(near)
        sources.update(str(v.bound_source) for v in rs.vertices)
    per_vertex = 1.0 - (1.0 - confidence) / directions
    median = float(np.median(times))
    return ReachCoverage(Coverage(bad_sets, seeds, allowed(seeds, confidence), median, sources, close_sets),
                         Coverage(bad_vertices, total, allowed(total, per_vertex), median, sources, close))
