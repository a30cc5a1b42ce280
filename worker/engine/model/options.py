"""Solver options: a plain dataclass with no numerics, so the service's models can read its defaults
without importing the engine's numerical libraries."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["METHOD_OPTIONS", "Options", "inapplicable"]


@dataclass
class Options:
    """Solver options; :data:`METHOD_OPTIONS` says which of them each method reads."""

    confidence: float = 0.99
    time_limit_s: float = 30.0
    seed: int = 0
    tolerance: float = 1e-3          # target certified margin (at least 1e-5: see docs/certificates.md)
    randomizations: int = 8          # independent RQMC randomizations
    optimizer_points: int = 32       # points per randomization while optimizing
    min_points: int = 64             # points per randomization to start certifying
    max_points: int = 1 << 18        # cap on points per randomization when certifying (tolerance 1e-5 fits)
    max_iterations: int = 200
    mc_samples: int = 0              # > 0: also report a plain Monte Carlo check
    grid_spacing: float | list[float] = 0.05   # DP only
    input_spacing: float | list[float] = 0.1   # DP only
    disturbance_sigmas: float = 4.0  # DP only: kernel truncation in standard deviations
    memory_mb: float = 2048.0        # working memory of one solve (point sets, DP grids): the worker's budget
    return_value_function: bool = False  # DP only
    simultaneous: bool = True        # candidate plans: certify each at 1 - (1 - confidence) / K


_SAMPLING = frozenset({"confidence", "seed", "tolerance", "randomizations", "optimizer_points", "min_points",
                       "max_points", "max_iterations", "mc_samples"})
METHOD_OPTIONS: dict[str, frozenset[str]] = {
    "ftbu": frozenset({"time_limit_s", "simultaneous"}) | _SAMPLING,
    "affine": frozenset({"time_limit_s"}) | _SAMPLING,      # its open-loop start is an FTBU solve
    "chance": frozenset({"time_limit_s", "max_iterations", "mc_samples", "seed"}),   # Boole's bound is exact
    "dp": frozenset({"time_limit_s", "grid_spacing", "input_spacing", "disturbance_sigmas", "return_value_function"}),
}
"""The options each method reads (``memory_mb`` is the server's, not a request's).  Giving any other
one is an error, not silently ignored (python-control's convention for keywords)."""


def inapplicable(method: str, given: Iterable[str]) -> list[str]:
    """The options among ``given`` that ``method`` does not read, sorted (empty for an unknown method)."""
    allowed = METHOD_OPTIONS.get(method)
    return [] if allowed is None else sorted(set(given) - allowed)
