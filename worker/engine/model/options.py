"""Solver options and their constraints, declared once (scikit-learn's parameter-constraint style).

A plain dataclass with no numerics, so the service's models can read its defaults and
constraints without importing the engine's numerical libraries.  :data:`CONSTRAINTS` is
what the engine checks (:func:`worker.engine.methods.registry.option_errors`, naming
``options.<name>``) and what the service's request model is built from.  Which options
a method reads is the method's own declaration (:mod:`worker.engine.methods`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

__all__ = ["CONSTRAINTS", "DEFAULT_MEMORY_MB", "SERVER_OPTIONS", "Constraint", "Flag", "Interval", "Options",
           "Spacings"]

DEFAULT_MEMORY_MB = 4096.0
"""The working memory of one solve when nobody says otherwise (the service passes its ``worker_memory_mb``)."""


@dataclass
class Options:
    """Solver options; each method declares which of them it reads."""

    confidence: float = 0.99
    time_limit_s: float = 30.0
    seed: int = 0
    tolerance: float = 1e-3          # target certified margin (at least 1e-5: see docs/certificates.md)
    randomizations: int = 8          # independent RQMC randomizations
    optimizer_points: int = 32       # points per randomization while optimizing
    min_points: int = 64             # points per randomization to start certifying
    max_points: int = 1 << 18        # cap on points per randomization when certifying (tolerance 1e-5 fits)
    max_iterations: int = 500
    mc_samples: int = 0              # > 0: also report a plain Monte Carlo check
    grid_spacing: float | list[float] = 0.05   # DP only
    input_spacing: float | list[float] = 0.1   # DP only
    disturbance_sigmas: float = 4.0  # DP only: kernel truncation in standard deviations
    memory_mb: float = DEFAULT_MEMORY_MB   # working memory of one solve (point sets, DP grids): the worker's budget
    return_value_function: bool = False  # DP only
    simultaneous: bool = True        # candidate plans: certify each at 1 - (1 - confidence) / K


class Constraint:
    """What values an option may take; :meth:`error` says why a value is refused (None: accepted)."""

    description: str

    def error(self, value: Any) -> str | None:
        raise NotImplementedError


@dataclass(frozen=True)
class Interval(Constraint):
    """A finite number of ``kind`` (``int`` or ``float``) within the bounds (``None``: unbounded side);
    ``closed`` says which bounds belong to the interval, as in scikit-learn's ``Interval``."""

    kind: type
    low: float | None
    high: float | None
    closed: str = "both"             # "both", "left", "right" or "neither"
    description: str = ""

    def bounds(self) -> dict[str, float]:
        """The bounds as pydantic's ``Field`` keywords (``ge``/``gt``, ``le``/``lt``)."""
        out: dict[str, float] = {}
        if self.low is not None:
            out["ge" if self.closed in ("both", "left") else "gt"] = self.low
        if self.high is not None:
            out["le" if self.closed in ("both", "right") else "lt"] = self.high
        return out

    def error(self, value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                self.kind is int and not float(value).is_integer()):
            return f"must be {'an integer' if self.kind is int else 'a number'}, got {value!r}"
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
        if self.low is not None:
            closed = self.closed in ("both", "left")
            if value < self.low or (value == self.low and not closed):
                return f"must be {'>=' if closed else '>'} {self.low:g}, got {value:g}"
        if self.high is not None:
            closed = self.closed in ("both", "right")
            if value > self.high or (value == self.high and not closed):
                return f"must be {'<=' if closed else '<'} {self.high:g}, got {value:g}"
        return None


@dataclass(frozen=True)
class Spacings(Constraint):
    """One positive finite spacing, or a non-empty list of them (one per axis; the length is the method's check)."""

    description: str = ""

    def error(self, value: Any) -> str | None:
        values = value if isinstance(value, list | tuple) else [value]
        if not values:
            return "expected one spacing or a non-empty list"
        for v in values:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                return "spacings must be positive and finite"
        return None


@dataclass(frozen=True)
class Flag(Constraint):
    """``True`` or ``False``."""

    description: str = ""

    def error(self, value: Any) -> str | None:
        return None if isinstance(value, bool) else f"must be true or false, got {value!r}"


CONSTRAINTS: dict[str, Constraint] = {
    "confidence": Interval(float, 0.5, 0.999999, description="Confidence of the certified lower bound."),
    "time_limit_s": Interval(float, 0, None, "neither", description="Time budget; past it the best certified bound "
                             "so far is returned with status `time_limit`. At most the server's max_time_limit_s."),
    "seed": Interval(int, 0, 2**63 - 1, description="Seed of the randomized quasi-Monte Carlo point sets."),
    # below 1e-5 a margin needs > ln(1/(1-confidence)) / tolerance ~ 1e6-1e7 points per query (docs/certificates.md)
    "tolerance": Interval(float, 1e-5, 1, description="Target certified margin (the estimate minus the bound), "
                          "at least 1e-5."),
    "randomizations": Interval(int, 2, 1024, description="Independent RQMC randomizations (at least 2: the "
                               "certificate's t margin needs a spread)."),
    "optimizer_points": Interval(int, 1, 2**20, description="Points per randomization while optimizing."),
    "min_points": Interval(int, 1, 2**24, description="Points per randomization to start certifying (at most "
                           "max_points)."),
    "max_points": Interval(int, 1, 2**24, description="Cap on points per randomization when certifying."),
    "max_iterations": Interval(int, 1, 100_000, description="Optimizer iterations per initial state."),
    "mc_samples": Interval(int, 0, None, description="> 0: also report a plain Monte Carlo check with this many "
                           "samples (at most the server's max_mc_samples)."),
    "grid_spacing": Spacings(description="DP: state grid spacing, one value or one per axis."),
    "input_spacing": Spacings(description="DP: input grid spacing, one value or one per input."),
    "disturbance_sigmas": Interval(float, 0, 20, "right", description="DP: disturbance kernel truncation in "
                                   "standard deviations."),
    "memory_mb": Interval(float, 0, None, "neither", description="Working memory of one solve in MiB (the "
                          "server's worker_memory_mb; not a request option)."),
    "return_value_function": Flag(description="DP: include the value function on the grid in `grid`."),
    "simultaneous": Flag(description="Candidate plans (`input_sequences`, K of them): certify each at confidence "
                         "1 - (1 - confidence) / K, so that the best of them keeps `confidence`."),
}
"""Every option's constraint and description: the engine's checks and the request model's bounds."""

SERVER_OPTIONS = frozenset({"memory_mb"})
"""Options the server sets for every request (never a client's), read by every method."""
