"""Compiled simulation of a saturated affine closed loop (numba): hit flags, and the smoothed objective.

The loop is ``u_k = sat(d_k + X_k x_0 + sum_{j<k} K_{k,j} e_j + S_k x_k)`` (X a feedback on the initial
state, S a state feedback: tracking controllers), ``e_k = G_k z_k + ebar_k`` (z standard normal),
``x_{k+1} = A_k x_k + B_k u_k + e_k``, success when every x_{k+1} keeps the interval rows of its tube
set.  A Gaussian belief about x0 starts each trajectory from its own ``x_0 = mean + R_0 z_0`` (z_0
standard normal, part of the trajectory's draws), which must then keep the rows of K_0 too.  In numpy every step is a
dozen array passes over all trajectories; here one scalar loop per trajectory does the whole
horizon, stops at the first violated row and never materializes the innovations (measured on a
shared machine, against the numpy loop given the innovations: 1.8-1.9x on CWH and the double
integrator, 1.1x on the 10-state chain; the search's objective with its reverse pass 1.6-2.7x).
Saturation is exactly :func:`worker.engine.solvers.affine.saturate`: clipping for a box, the
radial pull toward the centre for a polytope (with the same final check, so every input used
satisfies the constraints exactly).  Single-threaded on purpose, like the other kernels (one
worker process per core).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..model.problem import Gaussian, Problem
from ..model.sets import Box, Polytope, intervals_of
from .kernel import FAST

__all__ = ["Loop", "loop_data", "hits", "smoothed"]

_PULL = 1.0 - 1e-12      # the polytope pull lands this fraction of the way to the boundary


@dataclass(frozen=True)
class Loop:
    """A problem's closed-loop data, packed for the kernels (independent of the policy)."""

    A: np.ndarray        # (N, n, n)
    B: np.ndarray        # (N, n, m)
    G: np.ndarray        # (N, n, r): e_k = G_k z_k + ebar_k
    ebar: np.ndarray     # (N, n)
    C: np.ndarray        # (N, qmax, n) interval rows of the tube sets
    lo: np.ndarray       # (N, qmax)
    hi: np.ndarray       # (N, qmax)
    q: np.ndarray        # (N,) rows per step
    box: bool            # box input set (clip) or polytope (pull toward ``centre``)
    ulo: np.ndarray      # (m,) box bounds (box only)
    uhi: np.ndarray
    H: np.ndarray        # (p, m) polytope rows (polytope only)
    g: np.ndarray        # (p,)
    centre: np.ndarray   # (m,)
    C0: np.ndarray       # (q0, n) interval rows of K_0 (the initial set; none: q0 = 0), checked for a belief
    lo0: np.ndarray      # (q0,)
    hi0: np.ndarray


def loop_data(problem: Problem, centre: np.ndarray) -> Loop:
    """Pack ``problem`` (Gaussian disturbance) with the saturation centre ``centre``."""
    d = problem.system.disturbance
    assert isinstance(d, Gaussian)
    N, n, m = problem.horizon, problem.n, problem.m
    L = d.sqrt()
    G = np.stack([problem.Fs[k] @ L for k in range(N)])
    ebar = np.stack([problem.Fs[k] @ d.mean for k in range(N)])
    ivs = [intervals_of(s) for s in problem.tube]
    qmax = max(1, max(iv.C.shape[0] for iv in ivs))
    C, lo, hi = np.zeros((N, qmax, n)), np.zeros((N, qmax)), np.zeros((N, qmax))
    for k, iv in enumerate(ivs):
        C[k, :iv.C.shape[0]], lo[k, :iv.lo.size], hi[k, :iv.hi.size] = iv.C, iv.lo, iv.hi
    q = np.array([iv.C.shape[0] for iv in ivs], dtype=np.int64)
    iv0 = intervals_of(problem.initial_set) if problem.initial_set is not None else None
    initial = (np.zeros((0, n)), np.zeros(0), np.zeros(0)) if iv0 is None else (iv0.C, iv0.lo, iv0.hi)
    s = problem.input_set
    if isinstance(s, Box):
        return Loop(np.ascontiguousarray(problem.As), np.ascontiguousarray(problem.Bs), G, ebar, C, lo, hi, q,
                    True, s.lower.copy(), s.upper.copy(), np.zeros((0, m)), np.zeros(0), np.asarray(centre, float),
                    *initial)
    assert isinstance(s, Polytope)
    return Loop(np.ascontiguousarray(problem.As), np.ascontiguousarray(problem.Bs), G, ebar, C, lo, hi, q,
                False, np.zeros(m), np.zeros(m), s.H.copy(), s.g.copy(), np.asarray(centre, float), *initial)


def hits(loop: Loop, x0: np.ndarray, offsets: np.ndarray, feedback: np.ndarray | None, Z: np.ndarray,
         gain: np.ndarray | None = None, x0_feedback: np.ndarray | None = None, root: np.ndarray | None = None,
         Z0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(tube kept, tube kept with no input saturated) per trajectory of the standard normals Z (S, N, r).

    The unsaturated input is ``offsets[k] + X_k x_0`` (``x0_feedback``, (N m, n); None: none)
    ``+ sum_{j<k} K_{k,j} e_j`` (``feedback``, (N m, N n); None: none) ``+ gain[k] @ x_k`` (a state
    feedback on the state actually reached, (N, m, n); None: none), so tracking controllers run as
    flown, saturation feeding back through x.  A belief (``root``, n x r0, with the normals ``Z0``,
    (S, r0)) starts trajectory s at ``x0 + root @ Z0[s]``, which must lie in K_0; without one every
    trajectory starts at the point ``x0`` (its K_0 membership is the caller's).
    """
    S, N = Z.shape[0], Z.shape[1]
    n, m = x0.size, offsets.shape[1]
    ok, unsat = np.empty(S, np.bool_), np.empty(S, np.bool_)
    belief = root is not None and root.shape[1] > 0
    assert not belief or (Z0 is not None and Z0.shape == (S, root.shape[1]))  # type: ignore[union-attr]
    _hits(loop.A, loop.B, loop.G, loop.ebar, loop.C, loop.lo, loop.hi, loop.q, loop.box, loop.ulo, loop.uhi,
          loop.H, loop.g, loop.centre, loop.C0, loop.lo0, loop.hi0, np.asarray(x0, float),
          np.ascontiguousarray(root, dtype=float) if belief else np.zeros((n, 0)),
          np.ascontiguousarray(Z0, dtype=float) if belief else np.zeros((S, 0)),
          np.ascontiguousarray(offsets, dtype=float),
          np.zeros((N * m, 0)) if x0_feedback is None else np.ascontiguousarray(x0_feedback, dtype=float),
          np.zeros((N * m, 0)) if feedback is None else np.ascontiguousarray(feedback, dtype=float),
          np.zeros((N, m, 0)) if gain is None else np.ascontiguousarray(gain, dtype=float).reshape(N, m, n),
          np.ascontiguousarray(Z), ok, unsat)
    return ok, unsat


@numba.njit(cache=True, fastmath=FAST, inline="always")
def _advance(A: np.ndarray, B: np.ndarray, e: np.ndarray, x: np.ndarray, u: np.ndarray, xn: np.ndarray) -> None:
    """One step of the loop in place: ``x <- A x + B u + e`` (``xn`` is scratch)."""
    n, m = B.shape
    for h in range(n):
        acc = e[h]
        for j in range(n):
            acc += A[h, j] * x[j]
        for j in range(m):
            acc += B[h, j] * u[j]
        xn[h] = acc
    x[:] = xn


@numba.njit(cache=True, fastmath=FAST)
def _hits(A: np.ndarray, B: np.ndarray, G: np.ndarray, ebar: np.ndarray, C: np.ndarray, lo: np.ndarray,
          hi: np.ndarray, q: np.ndarray, box: bool, ulo: np.ndarray, uhi: np.ndarray, H: np.ndarray, g: np.ndarray,
          c: np.ndarray, C0: np.ndarray, lo0: np.ndarray, hi0: np.ndarray, x0: np.ndarray, root: np.ndarray,
          Z0: np.ndarray, offsets: np.ndarray, x0_feedback: np.ndarray, feedback: np.ndarray, gain: np.ndarray,
          Z: np.ndarray, ok: np.ndarray, unsat: np.ndarray) -> None:
    S, N, r = Z.shape
    n, m = x0.size, offsets.shape[1]
    r0 = root.shape[1]
    innovation, state, initial = feedback.shape[1] > 0, gain.shape[2] > 0, x0_feedback.shape[1] > 0
    p = H.shape[0]
    slack = np.empty(p)
    for i in range(p):
        acc = g[i]
        for j in range(m):
            acc -= H[i, j] * c[j]
        slack[i] = acc
    e = np.zeros((N, n))
    x, xs, xn, v, u = np.empty(n), np.empty(n), np.empty(n), np.empty(m), np.empty(m)
    for s in range(S):
        for h in range(n):
            acc = x0[h]
            for t_ in range(r0):
                acc += root[h, t_] * Z0[s, t_]
            xs[h] = acc
        x[:] = xs
        good, free = True, True
        if r0 > 0:                  # a sampled x0 must lie in K_0
            for i in range(C0.shape[0]):
                y = 0.0
                for j in range(n):
                    y += C0[i, j] * xs[j]
                if not (y >= lo0[i] and y <= hi0[i]):
                    good = False
                    break
        for k in range(N if good else 0):
            for i in range(m):
                acc = offsets[k, i]
                if initial:
                    for h in range(n):
                        acc += x0_feedback[k * m + i, h] * xs[h]
                if innovation:
                    row = k * m + i
                    for j in range(k):
                        for h in range(n):
                            acc += feedback[row, j * n + h] * e[j, h]
                if state:
                    for h in range(n):
                        acc += gain[k, i, h] * x[h]
                v[i] = acc
            if box:
                for i in range(m):
                    u[i] = min(max(v[i], ulo[i]), uhi[i])
                    if u[i] != v[i]:
                        free = False
            else:
                t = -math.inf
                for i in range(p):
                    acc = 0.0
                    for j in range(m):
                        acc += H[i, j] * (v[j] - c[j])
                    t = max(t, acc / slack[i])
                if t > 1.0:
                    free = False
                    for j in range(m):
                        u[j] = c[j] + (v[j] - c[j]) / t * _PULL
                else:
                    u[:] = v
                for i in range(p):
                    acc = 0.0
                    for j in range(m):
                        acc += H[i, j] * u[j]
                    if acc > g[i]:
                        free = False
                        u[:] = c
                        break
            for h in range(n):
                acc = ebar[k, h]
                for t_ in range(r):
                    acc += G[k, h, t_] * Z[s, k, t_]
                e[k, h] = acc
            _advance(A[k], B[k], e[k], x, u, xn)
            for i in range(q[k]):
                y = 0.0
                for j in range(n):
                    y += C[k, i, j] * x[j]
                if not (y >= lo[k, i] and y <= hi[k, i]):
                    good = False
                    break
            if not good:
                break
        ok[s] = good
        unsat[s] = good and free


def smoothed(loop: Loop, X0: np.ndarray, offsets: np.ndarray, feedback: np.ndarray, x0_feedback: np.ndarray,
             E: np.ndarray, hu: np.ndarray, h_rows: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """``log mean_s prod_i sigmoid(margin_si / h_i)`` of the soft-clipped loop on initial states X0 (S, n)
    and innovations E (S, N, n), and its gradients in the offsets (N, m), the feedback (N m, N n; block
    strictly lower part only) and the initial-state feedback (N m, n): ``v_k = d_k + X_k x_0 + sum K e``.

    Box input sets: clipping becomes ``lo + hu softplus((v - lo)/hu) - hu softplus((v - hi)/hu)``
    (one-sided for a half-infinite side); rows of width ``h_rows`` (N, qmax).  Whether x_0 lies in K_0
    does not depend on the policy: the caller passes the initial states that do.
    """
    N, m = offsets.shape
    gd, gK, gX = np.zeros((N, m)), np.zeros_like(feedback), np.zeros_like(x0_feedback)
    value = _smoothed(loop.A, loop.B, loop.C, loop.lo, loop.hi, loop.q, loop.ulo, loop.uhi, hu, h_rows,
                      np.ascontiguousarray(X0, dtype=float), np.ascontiguousarray(offsets),
                      np.ascontiguousarray(feedback), np.ascontiguousarray(x0_feedback, dtype=float),
                      np.ascontiguousarray(E), gd, gK, gX)
    return value, gd, gK, gX


@numba.njit(cache=True)
def _soft(t: float) -> tuple[float, float]:
    """``(softplus(t), sigmoid(t))`` from one exponential; exact in double precision past |t| = 37."""
    if t > 37.0:
        return t, 1.0
    if t < -37.0:
        return 0.0, 0.0
    z = math.exp(-abs(t))
    if t >= 0.0:
        return t + math.log1p(z), 1.0 / (1.0 + z)
    return math.log1p(z), z / (1.0 + z)


@numba.njit(cache=True, fastmath=FAST)
def _smoothed(A: np.ndarray, B: np.ndarray, C: np.ndarray, lo: np.ndarray, hi: np.ndarray, q: np.ndarray,
              ulo: np.ndarray, uhi: np.ndarray, hu: np.ndarray, hrow: np.ndarray, X0: np.ndarray, d: np.ndarray,
              K: np.ndarray, P: np.ndarray, E: np.ndarray, gd: np.ndarray, gK: np.ndarray, gP: np.ndarray) -> float:
    S, N, n = E.shape
    m = d.shape[1]
    qmax = C.shape[1]
    logp = np.zeros(S)
    dsat = np.empty((S, N, m))
    gy = np.zeros((S, N, qmax))
    x, xn, v, u = np.empty(n), np.empty(n), np.empty(m), np.empty(m)
    for s in range(S):
        x[:] = X0[s]
        lp = 0.0
        for k in range(N):
            for i in range(m):
                acc = d[k, i]
                row = k * m + i
                for h in range(n):
                    acc += P[row, h] * X0[s, h]
                for j in range(k):
                    for h in range(n):
                        acc += K[row, j * n + h] * E[s, j, h]
                v[i] = acc
                lf, hf = math.isfinite(ulo[i]), math.isfinite(uhi[i])
                a, b = (v[i] - ulo[i]) / hu[i], (v[i] - uhi[i]) / hu[i]
                if lf and hf:
                    spa, sga = _soft(a)
                    spb, sgb = _soft(b)
                    u[i] = ulo[i] + hu[i] * (spa - spb)
                    dsat[s, k, i] = sga - sgb
                elif hf:
                    spb, sgb = _soft(b)
                    u[i] = v[i] - hu[i] * spb
                    dsat[s, k, i] = 1.0 - sgb
                elif lf:
                    spa, sga = _soft(-a)
                    u[i] = v[i] + hu[i] * spa
                    dsat[s, k, i] = 1.0 - sga
                else:
                    u[i] = v[i]
                    dsat[s, k, i] = 1.0
            _advance(A[k], B[k], E[s, k], x, u, xn)
            for i in range(q[k]):
                y = 0.0
                for j in range(n):
                    y += C[k, i, j] * x[j]
                w = 0.0
                if math.isfinite(lo[k, i]):
                    sp, sg = _soft((lo[k, i] - y) / hrow[k, i])
                    lp -= sp
                    w += sg
                if math.isfinite(hi[k, i]):
                    sp, sg = _soft((y - hi[k, i]) / hrow[k, i])
                    lp -= sp
                    w -= sg
                gy[s, k, i] = w / hrow[k, i]
        logp[s] = lp
    top = logp.max()
    total = 0.0
    for s in range(S):
        total += math.exp(logp[s] - top)
    lam, lam2, gv = np.empty(n), np.empty(n), np.empty(m)
    for s in range(S):
        w = math.exp(logp[s] - top) / total
        if w == 0.0:
            continue
        lam[:] = 0.0
        for k in range(N - 1, -1, -1):
            for i in range(q[k]):
                c = w * gy[s, k, i]
                for j in range(n):
                    lam[j] += c * C[k, i, j]
            for i in range(m):
                acc = 0.0
                for h in range(n):
                    acc += lam[h] * B[k, h, i]
                gv[i] = acc * dsat[s, k, i]
                gd[k, i] += gv[i]
                row = k * m + i
                for h in range(n):
                    gP[row, h] += gv[i] * X0[s, h]
                for j in range(k):
                    for h in range(n):
                        gK[row, j * n + h] += gv[i] * E[s, j, h]
            for j in range(n):
                acc = 0.0
                for h in range(n):
                    acc += lam[h] * A[k, h, j]
                lam2[j] = acc
            lam[:] = lam2
    return top + math.log(total) - math.log(S)
