"""A Gaussian belief about the initial state: x0 ~ N(mean, cov) instead of a known point.

The probability asked for is then over x0 and the disturbance together, and the
event includes x0 in the safe set (``Problem.initial_set``, K_0), so a belief
with mass outside the safe set is penalized by exactly that mass.  Plain data:
the estimators turn it into extra stacked rows (:func:`worker.engine.support.precompute.with_belief`)
or into sampled initial states (:mod:`worker.engine.estimators.sampled`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .disturbances import as_psd, as_vector, psd_sqrt
from .errors import InvalidProblem

__all__ = ["Belief", "InitialState", "initial_states", "mean_of"]


@dataclass(frozen=True, eq=False)
class Belief:
    """x0 ~ N(mean, cov): ``cov`` symmetric PSD (singular allowed; zero is the point ``mean``).

    ``root`` (n x r, ``root @ root.T = cov``) is the square root the estimators use.
    ``loc`` names the field in errors (``"x0"``, or ``"x0[2]"`` in a list).
    """

    mean: np.ndarray
    cov: np.ndarray
    loc: str = "x0"
    root: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mean = as_vector(f"{self.loc}.mean", self.mean)
        cov = as_psd(f"{self.loc}.cov", self.cov, mean.size)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "root", psd_sqrt(cov))

    @property
    def dim(self) -> int:
        return self.mean.size

    def key(self) -> str:
        """Content hash of the covariance (the mean is a query's, like a point x0: not part of any cache key)."""
        return hashlib.sha256(np.ascontiguousarray(self.cov).tobytes()).hexdigest()[:16]

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """``size`` draws of x0, shape (size, n)."""
        return self.mean + rng.standard_normal((size, self.root.shape[1])) @ self.root.T


InitialState = np.ndarray | Belief
"""A point x0 (shape (n,)) or a :class:`Belief`."""


def mean_of(x0: InitialState) -> np.ndarray:
    """The point, or the belief's mean."""
    return x0.mean if isinstance(x0, Belief) else x0


def _is_belief_spec(value: Any) -> bool:
    return isinstance(value, Belief | Mapping)


def initial_states(x0: Any, n: int) -> list[InitialState]:
    """``x0`` as a list of points and beliefs: a vector, a list of vectors, a belief (a :class:`Belief` or
    ``{"mean", "cov"}``) or a list of beliefs; a list mixing points and beliefs is refused."""
    items: Sequence[Any]
    if _is_belief_spec(x0):
        items, locs = [x0], ["x0"]
    elif isinstance(x0, Sequence) and len(x0) and any(_is_belief_spec(v) for v in x0):
        if not all(_is_belief_spec(v) for v in x0):
            raise InvalidProblem("x0", "a list of initial states must be all points or all beliefs "
                                 "({mean, cov}), not a mix")
        items, locs = x0, [f"x0[{i}]" for i in range(len(x0))]
    else:
        rows = x0 if isinstance(x0, Sequence | np.ndarray) and len(x0) and np.ndim(x0[0]) == 1 else [x0]
        for i, row in enumerate(rows):
            if np.ndim(row) != 1 or len(row) != n:
                raise InvalidProblem(f"x0[{i}]" if rows is x0 else "x0",
                                     f"expected {n} entries (n), got {len(row) if np.ndim(row) == 1 else 1}")
        pts = np.atleast_2d(np.asarray(rows, dtype=float))
        if not np.isfinite(pts).all():
            raise InvalidProblem("x0", "entries must be finite")
        return list(pts)
    out: list[InitialState] = []
    for v, loc in zip(items, locs, strict=True):
        mean = v.mean if isinstance(v, Belief) else np.asarray(v["mean"], float)
        if mean.shape != (n,):
            raise InvalidProblem(f"{loc}.mean", f"expected {n} entries (n), got shape {mean.shape}")
        out.append(v if isinstance(v, Belief) else Belief(mean, np.asarray(v["cov"], float), loc))
    return out
