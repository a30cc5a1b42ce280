"""Grid dynamic programming (the paper's DPBDA) for ``method="dp"``, n <= 4.

The recursion over a regular state grid is

    V_N = 1_{K_N},   V_k(x) = 1_{K_k}(x) max_{u in U-grid} E[V_{k+1}(A_k x + B_k u + F_k w)].

Grid values are cell averages: a cell cut by a set's boundary gets the
fraction of the cell inside the set (exact for boxes), which removes the O(h)
bias of point-sampled indicators.  The expectation is a *blur*: correlating
the grid of V_{k+1} with the cell masses of the zero-mean part of F_k w (a
separable 1-D filter per axis for a diagonal covariance, an n-D kernel
otherwise) gives E[V_{k+1}(y + F_k (w - mu))] at every grid point y; the mean
F_k mu joins the affine map.  The blurred grid is then interpolated
(multilinear) at A_k x + B_k u + F_k mu for every grid x and grid input, one
affine resampling per input.  That is O(G |U-grid|) per step and O(G) memory;
no G x G transition matrix is ever formed.

The grid covers the bounding box of the tube padded by the kernel radius
(``disturbance_sigmas`` standard deviations of F_k w per coordinate): a mean
that leaves the sets still has mass inside them, so V_k > 0 just outside.

Non-Gaussian disturbances (:mod:`worker.engine.model.disturbances`) supply their own kernel
of F_k (w - mean): exact per-axis CDF differences for Laplace and Uniform with a
diagonal F_k (separable), otherwise a histogram of 2^20 fixed-seed Monte Carlo
draws of F_k w (all rows for ``Samples``), truncated at the type's
``kernel_extent`` (its support, or the tail mass of the Gaussian truncation).

Solved problems are kept in the worker's byte-bounded cache keyed by (problem, grid options) so a
batch of x0, or a repeated query, reuses one DP solve.  The value at x0 is
max_u E[V_1(A_0 x0 + B_0 u + F_0 w)] evaluated at the exact x0 (no
interpolation of V_0): a grid approximation of V*(x0), not a certified bound.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage
from scipy.signal import fftconvolve
from scipy.special import ndtr

from ..model.disturbances import Disturbance, Gaussian, GridKernel, Laplace, Uniform, psd_sqrt
from ..model.errors import InvalidProblem
from ..model.problem import GridInfo, Options, Problem, QueryResult
from ..model.sets import Box, ConvexSet, Polytope, intervals_of
from ..support import stop
from ..support.cache import CACHE

__all__ = ["MAX_STATE_DIM", "DPPolicy", "GridInfo", "Plan", "clear_cache", "dp_policy", "grid_counts", "plan",
           "solve_dp"]

MAX_STATE_DIM = 4
_MAX_AXIS_POINTS = 2.0**40   # grid points per axis beyond which a count is refused outright
_KERNEL_NODES = 1 << 20      # quadrature nodes for a non-diagonal disturbance kernel
_CHUNK_POINTS = 1 << 20      # interpolation points per map_coordinates call
_GRID_ARRAYS = 8             # full-grid float64 equivalents alive during a step (with FFT temporaries)
_FFT_ARRAYS = 6              # extra full-grid float64 equivalents for an n-D FFT blur
_BLOCK_CELLS = 1 << 19       # grid cells per block of rows: a grid past this is stepped and blurred block by block

Progress = Callable[[float], None]


@dataclass(frozen=True, eq=False)
class _Grid:
    """A regular grid: point ``i`` has coordinates ``origin + i * spacing``."""

    origin: np.ndarray
    spacing: np.ndarray
    counts: tuple[int, ...]

    @property
    def cells(self) -> int:
        return int(np.prod(self.counts, dtype=np.int64))

    def axis(self, i: int) -> np.ndarray:
        return self.origin[i] + self.spacing[i] * np.arange(self.counts[i])

    def index(self, y: np.ndarray) -> np.ndarray:
        """Fractional grid indices of points ``y`` (shape (..., n))."""
        return (y - self.origin) / self.spacing


@dataclass(eq=False)
class _Solution:
    """A solved DP: ``blurred[k]`` is y -> E[V_{k+1}(y + F_k (w - mu))] on the grid (None if not kept)."""

    grid: _Grid
    inputs: np.ndarray           # (M, m) grid inputs inside the input set
    blurred: list[np.ndarray | None]
    info: GridInfo
    seconds: float

    @property
    def complete(self) -> bool:
        return all(b is not None for b in self.blurred)

    @property
    def first(self) -> np.ndarray:
        """``blurred[0]``, which every solution keeps (the values at x0 need it)."""
        b = self.blurred[0]
        assert b is not None
        return b

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self.blurred if b is not None)


# --------------------------------------------------------------------------- options and validation

def _spacings(value: float | list[float], d: int, name: str) -> np.ndarray:
    """Per-axis spacings from one value or a list of ``d``; ``name`` is the option (for the error)."""
    h = np.asarray(value, dtype=float).reshape(-1)
    if np.ndim(value) == 0:
        h = np.full(d, h[0])
    if h.size != d:
        raise InvalidProblem(f"options.{name}", f"expected one spacing or a list of {d}, got {h.size}")
    if not (np.isfinite(h).all() and (h > 0).all()):
        raise InvalidProblem(f"options.{name}", "spacings must be positive and finite")
    return h


def _bounds(problem: Problem) -> tuple[np.ndarray, np.ndarray, Box]:
    """Bounding box of the tube's union and of the input set; :class:`InvalidProblem` for an unbounded set."""
    n = problem.n
    if n > MAX_STATE_DIM:
        raise InvalidProblem("method", f"dp: state dimension {n} > {MAX_STATE_DIM}; grid DP is exponential in n, "
                         "use method ftbu or chance")
    lo = np.full(n, np.inf)
    hi = np.full(n, -np.inf)
    seen: dict[int, Box] = {}
    for k, s in enumerate(problem.tube):
        if id(s) not in seen:
            seen[id(s)] = s.bounding_box()
        box = seen[id(s)]
        bad = ~(np.isfinite(box.lower) & np.isfinite(box.upper))
        if bad.any():
            raise InvalidProblem(f"tube[{k}]", f"dp needs bounded sets; unbounded in x_{int(np.argmax(bad)) + 1}")
        lo = np.minimum(lo, box.lower)
        hi = np.maximum(hi, box.upper)
    ubox = problem.input_set.bounding_box()
    bad = ~(np.isfinite(ubox.lower) & np.isfinite(ubox.upper))
    if bad.any():
        raise InvalidProblem("input_set", f"dp needs bounded sets; unbounded in u_{int(np.argmax(bad)) + 1}")
    return lo, hi, ubox


def _input_grid(input_set: ConvexSet, box: Box, counts: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Grid over the input set's bounding box that includes both bounds per axis, kept inside the set."""
    axes = [np.linspace(a, b, c) for a, b, c in zip(box.lower, box.upper, counts, strict=True)]
    used = np.array([(b - a) / (c - 1) if c > 1 else 0.0 for a, b, c in zip(box.lower, box.upper, counts, strict=True)])
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, box.dim)
    if isinstance(input_set, Polytope):
        pts = pts[input_set.contains(pts)]
        if pts.shape[0] == 0:
            raise InvalidProblem("options.input_spacing",
                                 "no input grid point lies in the input set; use a finer spacing")
    return pts, used


# --------------------------------------------------------------------------- disturbance kernels

@dataclass(frozen=True, eq=False)
class _Kernel:
    """Masses of F (w - mu) on the grid offsets: per-axis 1-D filters or one n-D array."""

    axes: list[np.ndarray] | None
    full: np.ndarray | None
    radius: np.ndarray          # cells per axis

    def blur(self, V: np.ndarray, deadline: float = math.inf) -> np.ndarray | None:
        """``out[i] = sum_d mass[d] V[i + d]`` (a correlation), zero outside the grid; None when stopped
        (past ``deadline`` or cancelled: looked at between the blocks of a large grid, :func:`_blocked`)."""
        out: np.ndarray | None
        if self.full is not None:
            full = self.full[(slice(None, None, -1),) * V.ndim]
            out = _blocked(V, lambda W: fftconvolve(W, full, mode="same"), 0, int(self.radius[0]), deadline)
        else:
            out = V
            assert self.axes is not None      # separable when there is no full kernel
            for i, w in enumerate(self.axes):
                if w.size > 1 and out is not None:
                    shape = [1] * V.ndim
                    shape[i] = w.size
                    # the lines along axis i are filtered one by one: blocks across another axis need no overlap
                    # (a 1-D grid has none: its blocks overlap by the filter's radius)
                    across, overlap = ((1 if i == 0 else 0), 0) if V.ndim > 1 else (0, int(self.radius[0]))
                    out = _blocked(out, _filter(w[::-1].reshape(shape), i), across, overlap, deadline)
            if out is V:          # a delta kernel: nothing filtered
                out = V.copy()
        return None if out is None else np.clip(out, 0.0, 1.0, out=out)    # FFT round-off


def _filter(f: np.ndarray, axis: int) -> Callable[[np.ndarray], np.ndarray]:
    """The correlation of a grid with the 1-D filter ``f`` (shaped along ``axis``), zero outside."""
    return lambda W: fftconvolve(W, f, mode="same", axes=axis)


def _blocked(V: np.ndarray, f: Callable[[np.ndarray], np.ndarray], axis: int, overlap: int,
             deadline: float) -> np.ndarray | None:
    """``f(V)`` for an ``f`` that is local along ``axis`` (an output row reads the input rows within ``overlap``
    of it), computed by blocks of about ``_BLOCK_CELLS`` cells along ``axis`` (each from its rows and
    ``overlap`` more on each side), the stop looked at between blocks: None when stopped.  A grid within
    one block is one call."""
    G = V.shape[axis]
    step = max(1, _BLOCK_CELLS // max(V.size // max(G, 1), 1))
    if step >= G:
        return f(V)
    out = np.empty_like(V)

    def rows(a: int, b: int) -> tuple[slice, ...]:
        return (slice(None),) * axis + (slice(a, b),)
    for a in range(0, G, step):
        if stop.past(deadline):
            return None
        b = min(G, a + step)
        lo, hi = max(0, a - overlap), min(G, b + overlap)
        out[rows(a, b)] = f(V[rows(lo, hi)])[rows(a - lo, b - lo)]
    return out


def _cell_masses_1d(std: float, h: float, J: int) -> np.ndarray:
    """P(j h - h/2 <= std Z <= j h + h/2) for |j| <= J, normalised."""
    if std == 0.0:
        return np.ones(1)
    edges = (np.arange(-J, J + 2) - 0.5) * h / std
    w = np.diff(ndtr(edges))
    return w / w.sum()


def _root(cov: np.ndarray) -> np.ndarray | None:
    """None for a diagonal covariance (separable kernel), else an n x r square root of it."""
    scale = np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    off = cov - np.diag(np.diag(cov))
    if np.all(np.abs(off) <= 1e-12 * np.maximum(scale, 1e-300)):
        return None
    return psd_sqrt(cov)


def _kernel_radius(cov: np.ndarray, h: np.ndarray, sigmas: float) -> np.ndarray:
    """Kernel half-widths in cells per axis, known before any kernel is built."""
    L = _root(cov)
    if L is None:
        return np.ceil(sigmas * np.sqrt(np.clip(np.diag(cov), 0.0, None)) / h - 1e-9).astype(int)
    return np.ceil(sigmas * np.abs(L).sum(axis=1) / h).astype(int) + 1


def _kernel(cov: np.ndarray, h: np.ndarray, sigmas: float) -> _Kernel:
    """The kernel of N(0, cov) on a grid of spacings ``h``, truncated at ``sigmas`` standard deviations.

    A diagonal covariance (zero variances allowed: a delta along that axis) gives exact
    cell masses from normal CDF differences.  Otherwise the masses come from a quadrature
    over z ~ N(0, I_r) on the range of a square root L (r = rank, so singular covariances
    work): nodes on a box [-sigmas, sigmas]^r, at most half a cell apart after mapping by
    L, each carrying its exact standard-normal mass, spread onto the offsets around L z
    with multilinear weights.  (Nearest-cell binning instead aliases: nodes half a cell
    apart fall on cell edges and np.rint rounds half to even, which shrank the kernel
    variance by 3%.)
    """
    n = h.size
    radius = _kernel_radius(cov, h, sigmas)
    L = _root(cov)
    if L is None:
        axes = [_cell_masses_1d(float(np.sqrt(max(cov[i, i], 0.0))), float(h[i]), int(radius[i])) for i in range(n)]
        return _Kernel(axes, None, radius)
    r = L.shape[1]
    steps = np.max(np.abs(L) / h[:, None], axis=0)            # cells moved per unit z_j
    q = np.maximum(np.ceil(4.0 * sigmas * steps), 1.0)         # half a cell per node
    if np.prod(q) > _KERNEL_NODES:
        q = np.maximum(np.floor(q * (_KERNEL_NODES / np.prod(q)) ** (1.0 / r)), 1.0)
    zs, ws = [], []
    for qj in q.astype(int):
        edges = np.linspace(-sigmas, sigmas, qj + 1)
        zs.append(0.5 * (edges[1:] + edges[:-1]))
        ws.append(np.diff(ndtr(edges)))
    Z = np.stack(np.meshgrid(*zs, indexing="ij"), axis=-1).reshape(-1, r)
    W = np.prod(np.stack(np.meshgrid(*ws, indexing="ij"), axis=-1).reshape(-1, r), axis=1)
    pos = Z @ L.T / h
    base = np.floor(pos).astype(np.int64)
    frac = pos - base
    shape = tuple(int(2 * J + 1) for J in radius)
    full = np.zeros(int(np.prod(shape)))
    for corner in itertools.product((0, 1), repeat=n):
        c = np.array(corner)
        wc = W * np.prod(np.where(c == 1, frac, 1.0 - frac), axis=1)
        full += np.bincount(np.ravel_multi_index((base + c + radius).T, shape, mode="clip"), weights=wc,
                            minlength=full.size)
    return _Kernel(None, (full / full.sum()).reshape(shape), radius)


def _is_separable(dist: Disturbance, F: np.ndarray) -> bool:
    """Whether the kernel of F w is a product of per-axis filters (exact CDF differences)."""
    if isinstance(dist, Gaussian):
        return _root(F @ dist.cov @ F.T) is None
    return isinstance(dist, Laplace | Uniform) and F.shape[0] == F.shape[1] and bool(np.all(F == np.diag(np.diag(F))))


def _disturbance_radius(dist: Disturbance, F: np.ndarray, h: np.ndarray, sigmas: float) -> np.ndarray:
    """Kernel half-widths in cells per axis (non-Gaussian: the type's ``kernel_extent``)."""
    if isinstance(dist, Gaussian):
        return _kernel_radius(F @ dist.cov @ F.T, h, sigmas)
    assert isinstance(dist, GridKernel)
    return np.ceil(dist.kernel_extent(F, sigmas) / h - 1e-9).astype(int)


def _disturbance_kernel(dist: Disturbance, F: np.ndarray, h: np.ndarray, sigmas: float,
                        radius: np.ndarray) -> _Kernel:
    """The kernel of F (w - mean): Gaussian quadrature as before, else the type's ``grid_masses``."""
    if isinstance(dist, Gaussian):
        return _kernel(F @ dist.cov @ F.T, h, sigmas)
    assert isinstance(dist, GridKernel)
    masses = dist.grid_masses(F, h, radius)
    if isinstance(masses, list):
        return _Kernel(masses, None, radius)
    return _Kernel(None, masses, radius)


# --------------------------------------------------------------------------- sets on the grid

def _coverage(s: ConvexSet, grid: _Grid, deadline: float = math.inf) -> np.ndarray | None:
    """Fraction of each grid cell inside ``s``, per interval row ``lo <= c x <= hi``; None when stopped
    (looked at between blocks of about ``_BLOCK_CELLS`` cells).

    Each row contributes the overlap of the cell's projection [c x - w/2, c x + w/2]
    (w = sum |c_i| h_i) with [lo, hi]; the product over rows is exact for boxes.
    """
    iv = intervals_of(s)
    n = grid.origin.size
    out = np.empty(grid.counts)
    axes = [grid.axis(i) for i in range(n)]
    step = max(1, _BLOCK_CELLS // max(grid.cells // grid.counts[0], 1))
    for a in range(0, grid.counts[0], step):
        if stop.past(deadline):
            return None
        block = out[a:a + step]
        block.fill(1.0)
        local = [axes[0][a:a + step], *axes[1:]]
        for c, lo, hi in zip(iv.C, iv.lo, iv.hi, strict=True):
            w = float(np.abs(c) @ grid.spacing)
            proj = sum(c[i] * local[i].reshape([-1 if j == i else 1 for j in range(n)]) for i in range(n))
            if w == 0.0:
                block *= float(lo <= 0.0 <= hi)
                continue
            frac = (np.minimum(hi, proj + 0.5 * w) - np.maximum(lo, proj - 0.5 * w)) / w
            block *= np.clip(frac, 0.0, 1.0)
    return out


# --------------------------------------------------------------------------- the recursion

def _step(Vb: np.ndarray, weight: np.ndarray, grid: _Grid, A: np.ndarray, B: np.ndarray, shift: np.ndarray,
          inputs: np.ndarray, deadline: float = math.inf) -> np.ndarray | None:
    """``weight(x) * max_u Vb(A x + B u + shift)`` on the grid, computed on the box where weight > 0;
    None when stopped inside the step (past ``deadline`` or cancelled: looked at after each input's
    pass over a block of about ``_BLOCK_CELLS`` cells of the box, one interpolation each)."""
    out = np.zeros(grid.counts)
    inside = weight != 0.0
    spans = [np.flatnonzero(inside.any(axis=tuple(j for j in range(weight.ndim) if j != i)))
             for i in range(weight.ndim)]
    if spans[0].size == 0:
        return out
    first = np.array([a[0] for a in spans])
    last = np.array([a[-1] for a in spans])
    sub = tuple(slice(int(a), int(b) + 1) for a, b in zip(first, last, strict=True))
    shape = tuple(int(v) for v in last - first + 1)
    h = grid.spacing
    matrix = A * h[None, :] / h[:, None]                       # index-space linear map
    base = grid.index(A @ (grid.origin + first * h) + shift)
    rows = max(1, _BLOCK_CELLS // max(int(np.prod(shape[1:])), 1))      # of the box, per block
    acc = np.empty((min(rows, shape[0]), *shape[1:]))
    tmp = np.empty_like(acc)
    offsets = [base + (B @ u) / h for u in inputs]
    for a in range(0, shape[0], rows):
        b = min(shape[0], a + rows)
        best, block = acc[:b - a], tmp[:b - a]
        best.fill(0.0)
        for offset in offsets:
            if stop.past(deadline):
                return None
            # row a + i of the box reads the input at matrix (a + i, ...) + offset
            ndimage.affine_transform(Vb, matrix, offset=offset + matrix[:, 0] * a, output_shape=block.shape,
                                     output=block, order=1, mode="constant", cval=0.0, prefilter=False)
            np.maximum(best, block, out=best)
        rows_in_grid = (slice(int(first[0]) + a, int(first[0]) + b), *sub[1:])
        np.multiply(best, weight[rows_in_grid], out=out[rows_in_grid])
    return out


def _q_values(Vb: np.ndarray, grid: _Grid, A: np.ndarray, B: np.ndarray, shift: np.ndarray,
              inputs: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``Q[p, j] = Vb(A X[p] + B inputs[j] + shift)`` by multilinear interpolation, zero off the grid (the task's
    stop looked at between chunks of ``_CHUNK_POINTS`` interpolations)."""
    X = np.atleast_2d(X)
    M = inputs.shape[0]
    ys = X @ A.T + shift
    Bu = inputs @ B.T
    out = np.empty((X.shape[0], M))
    step = max(1, _CHUNK_POINTS // M)
    for s in range(0, X.shape[0], step):
        if s and stop.past():
            raise stop.stopped("the DP's values were not interpolated within the time limit")
        coords = grid.index(ys[s:s + step, None, :] + Bu[None, :, :]).reshape(-1, grid.origin.size)
        vals = ndimage.map_coordinates(Vb, coords.T, order=1, mode="constant", cval=0.0, prefilter=False)
        out[s:s + step] = vals.reshape(-1, M)
    return np.clip(out, 0.0, 1.0, out=out)


def _memory_mb(cells: float, stored: int, kernel_cells: int, inputs: int, m: int) -> float:
    """Estimated peak: work grids, kept blurred grids, an n-D kernel with its FFT temporaries, the inputs."""
    arrays = _GRID_ARRAYS + stored + (_FFT_ARRAYS if kernel_cells else 0)
    return (cells * arrays + kernel_cells + inputs * m) * 8 / 2**20


@dataclass(frozen=True, eq=False)
class Plan:
    """The DP's grids and memory, known before anything is built (validation and the engine share it)."""

    grid: _Grid
    ubox: Box
    ucounts: list[int]
    radii: dict[bytes, np.ndarray]
    general: list[bytes]
    nbytes: int            # estimated peak of the solve
    stored_bytes: int      # what the cache keeps of it (the blurred grids)


def grid_counts(lower: np.ndarray, upper: np.ndarray, spacing: np.ndarray, loc: str) -> list[int]:
    """Grid points per axis: the fewest equal steps of at most ``spacing`` from bound to bound.

    The one count of grid points used by validation and by the solve; a count past
    2^40 on any axis (a spacing far below the width, or an infinite width) is an
    :class:`InvalidProblem` naming ``loc``.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        steps = (np.asarray(upper, dtype=float) - np.asarray(lower, dtype=float)) / spacing
    if not (np.isfinite(steps).all() and (steps < _MAX_AXIS_POINTS).all()):
        raise InvalidProblem(loc, f"the grid would have more than {_MAX_AXIS_POINTS:.0e} points on an axis; "
                             "use a coarser spacing or smaller sets")
    return [int(np.ceil(v - 1e-9)) + 1 for v in steps]


def plan(problem: Problem, options: Options, keep_all: bool = False) -> Plan:
    """Validate the DP options and size its grids; :class:`InvalidProblem` for unbounded sets or bad spacings."""
    n, N = problem.n, problem.horizon
    lo, hi, ubox = _bounds(problem)
    h = _spacings(options.grid_spacing, n, "grid_spacing")
    hu = _spacings(options.input_spacing, problem.m, "input_spacing")
    sigmas = float(options.disturbance_sigmas)
    if not (np.isfinite(sigmas) and sigmas > 0):
        raise InvalidProblem("options.disturbance_sigmas", "must be positive and finite")
    ucounts = grid_counts(ubox.lower, ubox.upper, hu, "options.input_spacing")
    dist = problem.system.disturbance
    Fs = {F.tobytes(): F for F in problem.Fs}
    inner = grid_counts(lo, hi, h, "options.grid_spacing")
    with np.errstate(over="ignore", invalid="ignore"):
        radii = {key: _disturbance_radius(dist, F, h, sigmas) for key, F in Fs.items()}
    if any(((r < 0) | (r > _MAX_AXIS_POINTS)).any() for r in radii.values()):
        raise InvalidProblem("options.grid_spacing", "the disturbance kernel would span more than "
                             f"{_MAX_AXIS_POINTS:.0e} cells on an axis; use a coarser spacing")
    general = [key for key, F in Fs.items() if not _is_separable(dist, F)]
    pad = np.max(list(radii.values()), axis=0) + 1
    counts = tuple(int(c) + 2 * int(p) for c, p in zip(inner, pad, strict=True))
    grid = _Grid(lo - pad * h, h, counts)
    kernel_cells = max((int(np.prod(2 * radii[key] + 1)) for key in general), default=0)
    ucells = int(np.prod(ucounts, dtype=np.int64))
    stored = N if keep_all else 1
    nbytes = int(_memory_mb(float(np.prod(counts, dtype=float)), stored, kernel_cells, ucells, problem.m) * 2**20)
    return Plan(grid, ubox, ucounts, radii, general, nbytes, int(np.prod(counts, dtype=float)) * stored * 8)


def _solve(problem: Problem, options: Options, keep_all: bool, progress: Progress | None) -> _Solution:
    """Size the grid (refusing one over ``options.memory_mb``) and run the recursion."""
    t0 = time.perf_counter()
    N = problem.horizon
    pl = plan(problem, options, keep_all)
    grid, ubox, ucounts, radii, general = pl.grid, pl.ubox, pl.ucounts, pl.radii, pl.general
    counts, h, sigmas = grid.counts, grid.spacing, float(options.disturbance_sigmas)
    dist = problem.system.disturbance
    Fs = {F.tobytes(): F for F in problem.Fs}
    mb = pl.nbytes / 2**20
    if mb > options.memory_mb:
        raise InvalidProblem("options.grid_spacing", f"a grid of {grid.cells} cells ({' x '.join(map(str, counts))}) "
                             f"with {int(np.prod(ucounts))} inputs needs about {mb:.0f} MB, over the worker's "
                             f"memory budget of {options.memory_mb:g} MB; use a coarser grid_spacing or input_spacing")
    inputs, used_hu = _input_grid(problem.input_set, ubox, ucounts)
    kernels = {key: _disturbance_kernel(dist, F, h, sigmas, radii[key]) for key, F in Fs.items()}
    step_kernels = [kernels[F.tobytes()] for F in problem.Fs]
    shifts = problem.Fs @ dist.mean_vector()
    blurred: list[np.ndarray | None] = [None] * N
    deadline = t0 + options.time_limit_s

    def stopped(k: int) -> Exception:
        return stop.stopped(f"the DP did not finish within time_limit_s = {options.time_limit_s:g} s "
                            f"({N - 1 - k} of {N} steps done); use a coarser grid or a longer limit")
    V = _coverage(problem.tube[N - 1], grid, deadline)
    if V is None:
        raise stopped(N - 1)
    weight_key, weight = None, None
    for k in range(N - 1, -1, -1):
        Vb = step_kernels[k].blur(V, deadline)
        if Vb is None:
            raise stopped(k)
        if keep_all or k == 0:
            blurred[k] = Vb
        if k > 0:
            s = problem.tube[k - 1]
            if s.key() != weight_key:
                weight_key, weight = s.key(), _coverage(s, grid, deadline)
            if weight is None:
                raise stopped(k)
            stepped = _step(Vb, weight, grid, problem.As[k], problem.Bs[k], shifts[k], inputs, deadline)
            if stepped is None:
                raise stopped(k)
            V = stepped
        if progress is not None:
            progress(0.9 * (N - k) / N)
    info = GridInfo(
        lower=grid.origin.tolist(),
        upper=(grid.origin + (np.array(counts) - 1) * h).tolist(),
        spacing=h.tolist(),
        counts=list(counts),
        cells=grid.cells,
        input_lower=ubox.lower.tolist(),
        input_upper=ubox.upper.tolist(),
        input_spacing=used_hu.tolist(),
        input_counts=ucounts,
        input_points=int(inputs.shape[0]),
        disturbance_sigmas=sigmas,
        kernel="general" if general else "separable",
        memory_mb=round(mb, 3),
    )
    return _Solution(grid, inputs, blurred, info, time.perf_counter() - t0)


def _cache_key(problem: Problem, options: Options) -> tuple:
    def norm(v: float | list[float]) -> tuple[float, ...]:
        return tuple(float(x) for x in np.asarray(v, dtype=float).reshape(-1))
    return (problem.key(), norm(options.grid_spacing), norm(options.input_spacing),
            float(options.disturbance_sigmas))


def _cached(problem: Problem, options: Options, keep_all: bool,
            progress: Progress | None) -> tuple[_Solution, bool]:
    """The solution from the worker's cache (:mod:`worker.engine.support.cache`), else solved and kept if it fits."""
    key = ("dp", *_cache_key(problem, options))
    sol = CACHE.get(key)
    if sol is not None and (sol.complete or not keep_all):
        return sol, True
    sol = _solve(problem, options, keep_all, progress)
    CACHE.put(key, sol, sol.nbytes)
    return sol, False


# --------------------------------------------------------------------------- public API

def clear_cache() -> None:
    """Forget every cached DP solution (benchmarks time cold solves with it)."""
    CACHE.clear("dp")


@dataclass(frozen=True, eq=False)
class DPPolicy:
    """The grid DP policy: Q-values, greedy actions and values at arbitrary states.

    ``q_values(k, x)[p, j]`` is E[V_{k+1}(A_k x_p + B_k u_j + F_k w)] for the grid
    inputs ``inputs[j]``; ``action`` is its argmax over the input grid (the first on
    ties) and ``value`` is max_u Q at step 0, times the indicator of the initial set.
    """

    problem: Problem
    inputs: np.ndarray
    grid: GridInfo
    _sol: _Solution

    def q_values(self, k: int, x: np.ndarray) -> np.ndarray:
        p = self.problem
        Vb = self._sol.blurred[k]
        if Vb is None:
            raise ValueError(f"dp: step {k} was not kept; build the policy with dp_policy")
        shift = p.Fs[k] @ p.system.disturbance.mean_vector()
        return _q_values(Vb, self._sol.grid, p.As[k], p.Bs[k], shift, self.inputs, np.asarray(x, dtype=float))

    def action(self, k: int, x: np.ndarray) -> np.ndarray:
        """The maximizing grid input at step ``k``: shape (m,) for one state, (P, m) for P states."""
        x = np.asarray(x, dtype=float)
        u = self.inputs[np.argmax(self.q_values(k, x), axis=1)]
        return u[0] if x.ndim == 1 else u

    def value(self, x: np.ndarray) -> float | np.ndarray:
        """V*(x) from the grid: a float for one state, an array for (P, n) states."""
        x = np.asarray(x, dtype=float)
        v = self.q_values(0, x).max(axis=1)
        if self.problem.initial_set is not None:
            v = v * self.problem.initial_set.contains(np.atleast_2d(x))
        return float(v[0]) if x.ndim == 1 else v


def dp_policy(problem: Problem, options: Options | None = None) -> DPPolicy:
    """Solve (or fetch from the cache) the DP keeping every step's blurred value function."""
    sol, _ = _cached(problem, options or Options(), True, None)
    return DPPolicy(problem, sol.inputs, sol.info, sol)


def _value_function(problem: Problem, sol: _Solution, x0: np.ndarray) -> dict[str, Any]:
    """V_0 on the grid for n <= 2; for n = 3, 4 the 2-D slice over x_1, x_2 with the rest fixed at x0[2:]."""
    g = sol.grid
    A, B = problem.As[0], problem.Bs[0]
    shift = problem.Fs[0] @ problem.system.disturbance.mean_vector()
    init = problem.initial_set
    if problem.n <= 2:
        pts = np.stack(np.meshgrid(*[g.axis(i) for i in range(problem.n)], indexing="ij"), axis=-1)
        weight = np.ones(g.counts) if init is None else init.contains(pts).astype(float)
        V0 = _step(sol.first, weight, g, A, B, shift, sol.inputs)
        if V0 is None:
            raise stop.stopped("the DP's value function was not finished within the time limit")
        return {"axes": [g.axis(i).tolist() for i in range(problem.n)], "values": V0.tolist()}
    a0, a1 = g.axis(0), g.axis(1)
    pts = np.empty((a0.size, a1.size, problem.n))
    pts[..., 0], pts[..., 1] = a0[:, None], a1[None, :]
    pts[..., 2:] = x0[2:]
    flat = pts.reshape(-1, problem.n)
    V0 = _q_values(sol.first, g, A, B, shift, sol.inputs, flat).max(axis=1)
    if init is not None:
        V0 *= init.contains(flat)
    return {"axes": [a0.tolist(), a1.tolist()], "fixed": {"dims": list(range(2, problem.n)),
                                                          "values": x0[2:].tolist()},
            "values": V0.reshape(a0.size, a1.size).tolist()}


def solve_dp(problem: Problem, x0s: np.ndarray, options: Options,
             progress: Progress | None) -> tuple[list[QueryResult], GridInfo, bool, float]:
    """Grid DP values and first inputs for each row of ``x0s`` (shape (B, n)).

    Returns (results, grid, cache_hit, precompute_seconds); the DP solve is the
    precomputation (0 on a cache hit).  ``grid`` (:class:`GridInfo`) is the grid actually
    used, with the value function when ``options.return_value_function``.
    ``progress`` goes to 0.9 over the DP steps and to 1 over the initial states.
    """
    sol, hit = _cached(problem, options, False, progress)
    A, B = problem.As[0], problem.Bs[0]
    shift = problem.Fs[0] @ problem.system.disturbance.mean_vector()
    results: list[QueryResult] = []
    for i, x0 in enumerate(x0s):
        t = time.perf_counter()
        if problem.initial_set is not None and not bool(problem.initial_set.contains(x0)):
            results.append(QueryResult(x0=x0.tolist(), status="infeasible", value=0.0,
                                       message="x0 is outside the initial (safe) set",
                                       solve_s=time.perf_counter() - t))
        else:
            q = _q_values(sol.first, sol.grid, A, B, shift, sol.inputs, x0)[0]
            j = int(np.argmax(q))
            results.append(QueryResult(x0=x0.tolist(), status="optimal", value=float(q[j]),
                                       first_input=sol.inputs[j].tolist(), solve_s=time.perf_counter() - t))
        if progress is not None:
            progress(0.9 + 0.1 * (i + 1) / len(x0s))
    info = sol.info
    if options.return_value_function:
        info = dataclasses.replace(info, value_function=_value_function(problem, sol, x0s[0]))
    return results, info, hit, 0.0 if hit else sol.seconds
