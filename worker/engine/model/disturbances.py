"""Every disturbance type, the :class:`Disturbance` protocol they share, and the registry of their names.

:data:`DISTURBANCES` maps each request ``type`` tag to its class; the service's
models and validation derive the list of types and the shape of every field
from it (``FIELDS``).  Each type has ``dim``, ``sample(rng, size) -> (size, p)``, ``key()`` (content-hash
input), ``mean_vector()`` and ``covariance()`` (the moments; the moment-matched
Gaussian warm-starts the sampled FTBU); every type but :class:`Gaussian` (whose DP
kernel is Gaussian quadrature in :mod:`worker.engine.solvers.dp`) has, for grid DP, ``kernel_extent`` and
``grid_masses``: the cell masses of ``F (w - mean_vector())`` on grid offsets.
Cell masses are exact CDF differences where a closed form exists (Laplace and
Uniform coordinates mapped by a diagonal F: a separable kernel), otherwise a
histogram of :data:`KERNEL_DRAWS` Monte Carlo draws (all rows for ``Samples``).
Kernels are truncated to ``kernel_extent`` (the support, or the same two-sided
tail mass as the Gaussian's ``sigmas`` truncation) and renormalized, as the
Gaussian kernel is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, runtime_checkable

import numpy as np

from .errors import InvalidProblem

__all__ = ["DISTURBANCES", "KERNEL_DRAWS", "MIN_SAMPLES", "PSD_TOL", "Disturbance", "FieldShape", "Gaussian",
           "GaussianMixture", "GridKernel", "Laplace", "Samples", "StudentT", "Uniform", "as_matrix", "as_psd",
           "as_vector", "disturbance_from_spec", "psd_sqrt"]

PSD_TOL = 1e-9
"""Relative tolerance: eigenvalues of a covariance above ``-PSD_TOL * max|eig|`` count as >= 0."""

KERNEL_DRAWS = 1 << 20
"""Monte Carlo draws behind a DP kernel that has no closed-form cell masses."""

MIN_SAMPLES = 200
"""Fewest rows a ``Samples`` disturbance accepts."""

_KERNEL_SEED = 20240601      # fixed: a DP kernel is a deterministic function of the problem


def as_matrix(name: str, value: Any, shape: tuple[int | None, int | None]) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    if a.ndim != 2:
        raise InvalidProblem(name, f"expected a matrix, got an array with {a.ndim} dimensions")
    for want, got, what in zip(shape, a.shape, ("rows", "columns"), strict=True):
        if want is not None and want != got:
            raise InvalidProblem(name, f"expected {want} {what}, got {got}")
    if not np.isfinite(a).all():
        raise InvalidProblem(name, "entries must be finite")
    return a


def as_vector(name: str, value: Any, size: int | None = None) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise InvalidProblem(name, "expected a non-empty list of numbers")
    if size is not None and v.size != size:
        raise InvalidProblem(name, f"expected {size} entries, got {v.size}")
    if not np.isfinite(v).all():
        raise InvalidProblem(name, "entries must be finite")
    return v


def as_psd(name: str, value: Any, p: int) -> np.ndarray:
    """The one PSD check: a symmetric p x p matrix whose eigenvalues are >= ``-PSD_TOL * max|eig|``."""
    a = as_matrix(name, value, (p, p))
    if not np.allclose(a, a.T, rtol=1e-10, atol=1e-12):
        raise InvalidProblem(name, "must be symmetric")
    eig = np.linalg.eigvalsh(a)
    if eig.size and eig.min() < -PSD_TOL * max(1.0, np.abs(eig).max()):
        raise InvalidProblem(name, f"not positive semidefinite (min eigenvalue {eig.min():.3g})")
    return 0.5 * a + 0.5 * a.T          # halves first: no overflow for entries near the float limit


def psd_sqrt(a: np.ndarray) -> np.ndarray:
    """The one PSD square root: p x r ``L`` with ``L L^T = a``, r = the rank at ``PSD_TOL`` (singular allowed)."""
    vals, vecs = np.linalg.eigh(a)
    top = vals.max() if vals.size else 0.0
    keep = vals > PSD_TOL * top if top > 0 else np.zeros(vals.size, bool)
    return vecs[:, keep] * np.sqrt(vals[keep])


def _tail(sigmas: float) -> float:
    """Two-sided tail mass a Gaussian kernel drops at ``sigmas`` standard deviations."""
    from scipy.special import ndtr  # here, not at the top: the service's models import this module

    return float(2.0 * ndtr(-sigmas))


def _histogram(points: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Cell masses of the empirical distribution of ``points`` (S, n) on offsets |j_i| <= radius_i.

    Cell j is ``[j h - h/2, j h + h/2)`` per axis; points beyond the radius are dropped,
    the rest renormalized.
    """
    idx = np.floor(points / spacing + 0.5).astype(np.int64) + radius
    shape = tuple(int(2 * r + 1) for r in radius)
    inside = np.all((idx >= 0) & (idx < np.array(shape)), axis=1)
    counts = np.bincount(np.ravel_multi_index(idx[inside].T, shape), minlength=int(np.prod(shape)))
    total = counts.sum()
    if total == 0:
        raise InvalidProblem("options.grid_spacing",
                             "the disturbance kernel has no mass on the grid; use a finer spacing")
    return (counts / total).reshape(shape)


def _diagonal(F: np.ndarray) -> bool:
    return F.shape[0] == F.shape[1] and bool(np.all(F == np.diag(np.diag(F))))


def _separable(cdf_diff: Any, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> list[np.ndarray]:
    """Per-axis cell masses from ``cdf_diff(i, scale, lo_edges, hi_edges)`` for ``F_ii (w_i - mean_i)``."""
    out = []
    for i, (h, r) in enumerate(zip(spacing, radius, strict=True)):
        f = abs(float(F[i, i]))
        j = np.arange(-r, r + 1)
        if f == 0.0:
            out.append((j == 0).astype(float))
            continue
        w = cdf_diff(i, f, (j - 0.5) * h, (j + 0.5) * h)
        out.append(w / w.sum())
    return out


def _mc_masses(sample: Any, mean: np.ndarray, F: np.ndarray, spacing: np.ndarray,
               radius: np.ndarray) -> np.ndarray:
    w = sample(np.random.default_rng(_KERNEL_SEED), KERNEL_DRAWS)
    return _histogram((w - mean) @ F.T, spacing, radius)


FieldShape = Literal["vector", "square", "positive", "weights", "vectors", "squares", "rows"]
"""How a field's size relates to p, the disturbance dimension: ``vector`` p numbers, ``square`` a p x p
matrix, ``positive`` one number; ``weights`` k numbers, one per mixture component, with ``vectors`` /
``squares`` one p-vector / p x p matrix per component; ``rows`` any number of p-vectors."""


@runtime_checkable
class Disturbance(Protocol):
    """What the engine needs from a disturbance type (the request's ``system.disturbance``)."""

    type: ClassVar[str]                       # the request's ``type`` tag
    FIELDS: ClassVar[dict[str, FieldShape]]   # constructor fields, in order, with their shapes

    @property
    def dim(self) -> int:
        """p, the dimension of w."""
        ...

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` iid draws, shape (size, p)."""
        ...

    def key(self) -> bytes:
        """Bytes identifying the distribution (part of the precomputation's content hash)."""
        ...

    def mean_vector(self) -> np.ndarray:
        """E[w] (the location for a Student t)."""
        ...

    def covariance(self) -> np.ndarray:
        """Cov[w]; :class:`InvalidProblem` when it is infinite."""
        ...


@runtime_checkable
class GridKernel(Disturbance, Protocol):
    """A disturbance that supplies its own grid-DP kernel (every type but :class:`Gaussian`)."""

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        """Per state coordinate: how far the kernel of ``F (w - mean)`` reaches."""
        ...

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> list[np.ndarray] | np.ndarray:
        """Cell masses of ``F (w - mean)`` on offsets ``|j_i| <= radius_i`` (per axis when separable)."""
        ...


@dataclass(frozen=True, eq=False)
class Gaussian:
    """Disturbance ``w ~ N(mean, cov)``; ``cov`` symmetric PSD, singular allowed."""

    type: ClassVar[str] = "gaussian"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"mean": "vector", "cov": "square"}

    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        mean = as_vector("system.disturbance.mean", np.asarray(self.mean, dtype=float).reshape(-1))
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", as_psd("system.disturbance.cov", self.cov, mean.size))

    @property
    def dim(self) -> int:
        return self.mean.size

    def sqrt(self) -> np.ndarray:
        """A p x r square root ``L`` with ``L L^T = cov`` and r = numerical rank."""
        return psd_sqrt(self.cov)

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` draws, shape (size, p)."""
        L = self.sqrt()
        return self.mean + rng.standard_normal((size, L.shape[1])) @ L.T

    def key(self) -> bytes:
        return b"gauss" + self.mean.tobytes() + self.cov.tobytes()

    def mean_vector(self) -> np.ndarray:
        return self.mean

    def covariance(self) -> np.ndarray:
        return self.cov


@dataclass(frozen=True, eq=False)
class StudentT:
    """Multivariate t: ``w = mean + L z / sqrt(chi2_dof / dof)``, ``L L^T = scale``, z ~ N(0, I).

    ``mean`` is the location (the mean when dof > 1); the covariance is
    ``dof / (dof - 2) * scale`` and exists only for dof > 2.
    """

    type: ClassVar[str] = "student_t"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"mean": "vector", "scale": "square", "dof": "positive"}

    mean: np.ndarray
    scale: np.ndarray
    dof: float

    def __post_init__(self) -> None:
        mean = as_vector("system.disturbance.mean", self.mean)
        scale = as_psd("system.disturbance.scale", self.scale, mean.size)
        dof = float(self.dof)
        if not (np.isfinite(dof) and dof > 0):
            raise InvalidProblem("system.disturbance.dof", "must be positive and finite")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "dof", dof)

    @property
    def dim(self) -> int:
        return self.mean.size

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        L = psd_sqrt(self.scale)
        z = rng.standard_normal((size, L.shape[1])) @ L.T
        return self.mean + z / np.sqrt(rng.chisquare(self.dof, size) / self.dof)[:, None]

    def key(self) -> bytes:
        return b"student_t" + self.mean.tobytes() + self.scale.tobytes() + np.float64(self.dof).tobytes()

    def mean_vector(self) -> np.ndarray:
        return self.mean

    def covariance(self) -> np.ndarray:
        if self.dof <= 2.0:
            raise InvalidProblem("system.disturbance.dof",
                                 f"the covariance is infinite for dof <= 2 (got {self.dof:g})")
        return self.dof / (self.dof - 2.0) * self.scale

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        """Per state coordinate: the marginal t quantile keeping the Gaussian's mass at ``sigmas``."""
        from scipy.stats import t as student_t

        q = float(student_t.ppf(1.0 - 0.5 * _tail(sigmas), self.dof))
        return q * np.sqrt(np.clip(np.diag(F @ self.scale @ F.T), 0.0, None))

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> np.ndarray:
        return _mc_masses(self.sample, self.mean, F, spacing, radius)


@dataclass(frozen=True, eq=False)
class Laplace:
    """Independent coordinates ``w_i ~ Laplace(mean_i, scale_i)`` (density exp(-|x - mean|/scale) / 2 scale)."""

    type: ClassVar[str] = "laplace"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"mean": "vector", "scale": "vector"}

    mean: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        mean = as_vector("system.disturbance.mean", self.mean)
        scale = as_vector("system.disturbance.scale", self.scale, mean.size)
        if np.any(scale <= 0):
            raise InvalidProblem("system.disturbance.scale", "entries must be positive")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "scale", scale)

    @property
    def dim(self) -> int:
        return self.mean.size

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        return rng.laplace(self.mean, self.scale, (size, self.dim))

    def key(self) -> bytes:
        return b"laplace" + self.mean.tobytes() + self.scale.tobytes()

    def mean_vector(self) -> np.ndarray:
        return self.mean

    def covariance(self) -> np.ndarray:
        return np.diag(2.0 * self.scale**2)

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        """Box around the support kept: each coordinate cut where its tail mass equals the Gaussian's."""
        return np.abs(F) @ (self.scale * np.log(1.0 / _tail(sigmas)))

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> list[np.ndarray] | np.ndarray:
        if not _diagonal(F):
            return _mc_masses(self.sample, self.mean, F, spacing, radius)

        def cdf(x: np.ndarray, b: float) -> np.ndarray:
            return np.where(x < 0, 0.5 * np.exp(np.minimum(x, 0) / b), 1.0 - 0.5 * np.exp(-np.maximum(x, 0) / b))

        def cdf_diff(i: int, f: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return cdf(b, f * self.scale[i]) - cdf(a, f * self.scale[i])
        return _separable(cdf_diff, F, spacing, radius)


@dataclass(frozen=True, eq=False)
class Uniform:
    """Independent coordinates uniform on ``[lower_i, upper_i]``.

    ``lower_i == upper_i`` is allowed: that coordinate is the constant ``lower_i``.
    """

    type: ClassVar[str] = "uniform"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"lower": "vector", "upper": "vector"}

    lower: np.ndarray
    upper: np.ndarray

    def __post_init__(self) -> None:
        lo = as_vector("system.disturbance.lower", self.lower)
        hi = as_vector("system.disturbance.upper", self.upper, lo.size)
        if np.any(lo > hi):
            raise InvalidProblem("system.disturbance.upper", "must be >= lower in every coordinate")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return self.lower.size

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        return self.lower + (self.upper - self.lower) * rng.random((size, self.dim))

    def key(self) -> bytes:
        return b"uniform" + self.lower.tobytes() + self.upper.tobytes()

    def mean_vector(self) -> np.ndarray:
        return 0.5 * (self.lower + self.upper)

    def covariance(self) -> np.ndarray:
        return np.diag((self.upper - self.lower) ** 2 / 12.0)

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        return np.abs(F) @ (0.5 * (self.upper - self.lower))

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> list[np.ndarray] | np.ndarray:
        if not _diagonal(F):
            return _mc_masses(self.sample, self.mean_vector(), F, spacing, radius)
        half = 0.5 * (self.upper - self.lower)

        def cdf_diff(i: int, f: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            w = f * half[i]
            if w == 0.0:
                return ((a <= 0) & (0 < b)).astype(float)
            return np.clip((b + w) / (2 * w), 0, 1) - np.clip((a + w) / (2 * w), 0, 1)
        return _separable(cdf_diff, F, spacing, radius)


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """``w ~ sum_c weights_c N(means_c, covs_c)``; weights >= 0 summing to 1 (within 1e-9)."""

    type: ClassVar[str] = "gaussian_mixture"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"weights": "weights", "means": "vectors", "covs": "squares"}

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray

    def __post_init__(self) -> None:
        wts = as_vector("system.disturbance.weights", self.weights)
        if np.any(wts < 0) or abs(wts.sum() - 1.0) > 1e-9:
            raise InvalidProblem("system.disturbance.weights", "must be >= 0 and sum to 1")
        means = as_matrix("system.disturbance.means", self.means, (wts.size, None))
        covs = np.asarray(self.covs, dtype=float)
        p = means.shape[1]
        if covs.shape != (wts.size, p, p):
            raise InvalidProblem("system.disturbance.covs",
                                 f"expected {wts.size} matrices of {p} x {p}, got shape {covs.shape}")
        covs = np.stack([as_psd(f"system.disturbance.covs[{c}]", covs[c], p) for c in range(wts.size)])
        object.__setattr__(self, "weights", wts)
        object.__setattr__(self, "means", means)
        object.__setattr__(self, "covs", covs)

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        comp = rng.choice(self.weights.size, size=size, p=self.weights / self.weights.sum())
        out = np.empty((size, self.dim))
        for c in range(self.weights.size):
            sel = comp == c
            L = psd_sqrt(self.covs[c])
            out[sel] = self.means[c] + rng.standard_normal((int(sel.sum()), L.shape[1])) @ L.T
        return out

    def key(self) -> bytes:
        return b"gmix" + self.weights.tobytes() + self.means.tobytes() + self.covs.tobytes()

    def mean_vector(self) -> np.ndarray:
        return self.weights @ self.means

    def covariance(self) -> np.ndarray:
        d = self.means - self.mean_vector()
        return np.einsum("c,cij->ij", self.weights, self.covs) + (self.weights[:, None] * d).T @ d

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        shift = np.abs((self.means - self.mean_vector()) @ F.T)
        std = np.sqrt(np.clip(np.einsum("ij,cjk,ik->ci", F, self.covs, F), 0.0, None))
        return np.max(shift + sigmas * std, axis=0)

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> np.ndarray:
        return _mc_masses(self.sample, self.mean_vector(), F, spacing, radius)


@dataclass(frozen=True, eq=False)
class Samples:
    """The empirical distribution of ``samples`` (S x p, one row per iid draw, S >= MIN_SAMPLES).

    ``sample`` resamples rows with replacement; the sampled FTBU instead certifies
    on held-out rows (see :mod:`worker.engine.estimators.sampled`).
    """

    type: ClassVar[str] = "samples"
    FIELDS: ClassVar[dict[str, FieldShape]] = {"samples": "rows"}

    samples: np.ndarray

    def __post_init__(self) -> None:
        s = as_matrix("system.disturbance.samples", self.samples, (None, None))
        if s.shape[0] < MIN_SAMPLES or s.shape[1] == 0:
            raise InvalidProblem("system.disturbance.samples",
                                 f"need at least {MIN_SAMPLES} rows of at least one entry, "
                             f"got {s.shape[0]}")
        object.__setattr__(self, "samples", s)

    @property
    def dim(self) -> int:
        return self.samples.shape[1]

    @property
    def count(self) -> int:
        return self.samples.shape[0]

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        return self.samples[rng.integers(0, self.count, size)]

    def key(self) -> bytes:
        return b"samples" + np.ascontiguousarray(self.samples).tobytes()

    def mean_vector(self) -> np.ndarray:
        return self.samples.mean(axis=0)

    def covariance(self) -> np.ndarray:
        return np.atleast_2d(np.cov(self.samples, rowvar=False))

    def kernel_extent(self, F: np.ndarray, sigmas: float) -> np.ndarray:
        """The whole support: every row's ``F (w - mean)`` lies inside."""
        return np.max(np.abs((self.samples - self.mean_vector()) @ F.T), axis=0)

    def grid_masses(self, F: np.ndarray, spacing: np.ndarray, radius: np.ndarray) -> np.ndarray:
        return _histogram((self.samples - self.mean_vector()) @ F.T, spacing, radius)


DISTURBANCES: dict[str, type[Disturbance]] = {
    cls.type: cls for cls in (Gaussian, StudentT, Laplace, Uniform, GaussianMixture, Samples)}
"""Every disturbance type by its request ``type`` tag: the one list the service's models and validation use."""


def disturbance_from_spec(spec: dict[str, Any]) -> Disturbance:
    """The disturbance of a JSON object ``{"type": ..., <fields>}`` (:class:`InvalidProblem` naming the field)."""
    kind = spec.get("type")
    if kind not in DISTURBANCES:
        raise InvalidProblem("system.disturbance.type", f"must be one of {', '.join(DISTURBANCES)}, got {kind!r}")
    cls = DISTURBANCES[kind]
    missing = [f for f in cls.FIELDS if f not in spec]
    if missing:
        raise InvalidProblem(f"system.disturbance.{missing[0]}", f"required for type {kind!r}")
    return cls(*(spec[f] for f in cls.FIELDS))
