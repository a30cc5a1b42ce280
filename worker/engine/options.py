"""Solver options: a plain dataclass with no numerics, so the service's models can read its defaults
without importing the engine's numerical libraries."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Options"]


@dataclass
class Options:
    """Solver options shared by all methods (unknown ones are ignored by a method)."""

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
