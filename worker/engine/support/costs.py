"""What a request will cost a worker, in seconds, predicted before it runs.

The service gives every request a lane by this figure (interactive below about
half a second, bulk above: docs/operations.md) and refines it per method from
the times the workers report.  Each method registers its model in :data:`MODELS`
(``@model("name")``), like its memory estimate in :mod:`.sizes`; a new method
adds one function here.

The constants were measured on the double integrator and chains of integrators
(n = 2..40, N = 10..50) on a 2-core machine; the figures are orders of magnitude
(what decides a lane), not promises.  An anytime method never runs much past its
``time_limit_s``, so every prediction is capped by it.
"""

from __future__ import annotations

from collections.abc import Callable

from ..model.disturbances import Gaussian
from ..model.problem import Options, Problem

__all__ = ["MODELS", "model", "reach_seconds", "seconds"]

_POINT_S = 0.006          # a warm FTBU query of a small system (the double integrator: ~8 ms idle)
_PER_N2N_S = 1.7e-5       # and its growth with n^2 N (the n = 40, N = 10 chain: ~0.27 s)
_CHANCE_SHARE = 0.4       # Boole's bound alone costs about this share of an FTBU query
_SAMPLED_FACTOR = 4.0     # non-Gaussian disturbances: sampled trajectories instead of the exact estimators
_AFFINE_POINT_S = 1.0     # the affine search, validation and certificates of one small problem
_MC_ENTRY_S = 2e-8        # the Monte Carlo check: per simulated state entry (samples x N x n)
_DP_CELL_INPUT_S = 2e-8   # one grid cell interpolated for one input, per step
_RAY_EVALUATIONS = 12     # FTBU evaluations along one reach-set ray (bisection to its tolerance)

Model = Callable[[Problem, Options, int], float]
MODELS: dict[str, Model] = {}


def model(method: str) -> Callable[[Model], Model]:
    """Register ``fn(problem, options, batch) -> seconds`` as the time model of ``method``."""
    def register(fn: Model) -> Model:
        MODELS[method] = fn
        return fn
    return register


def _point_s(problem: Problem) -> float:
    """One warm FTBU query."""
    base = _POINT_S + _PER_N2N_S * problem.n ** 2 * problem.horizon
    return base if isinstance(problem.system.disturbance, Gaussian) else _SAMPLED_FACTOR * base


def _monte_carlo_s(problem: Problem, options: Options, batch: int) -> float:
    return batch * options.mc_samples * problem.horizon * problem.n * _MC_ENTRY_S


@model("ftbu")
def _ftbu(problem: Problem, options: Options, batch: int) -> float:
    return batch * _point_s(problem) + _monte_carlo_s(problem, options, batch)


@model("chance")
def _chance(problem: Problem, options: Options, batch: int) -> float:
    return batch * _CHANCE_SHARE * _point_s(problem) + _monte_carlo_s(problem, options, batch)


@model("affine")
def _affine(problem: Problem, options: Options, batch: int) -> float:
    return batch * (_AFFINE_POINT_S + 50 * _point_s(problem)) + _monte_carlo_s(problem, options, batch)


@model("dp")
def _dp(problem: Problem, options: Options, batch: int) -> float:
    from ..methods.dp import plan
    pl = plan(problem, options)
    inputs = 1
    for c in pl.ucounts:
        inputs *= c
    return pl.grid.cells * problem.horizon * (inputs + 10) * _DP_CELL_INPUT_S


def seconds(problem: Problem, method: str, options: Options, batch: int) -> float:
    """Predicted worker seconds of ``batch`` queries of ``method`` (capped by ``options.time_limit_s``)."""
    fn = MODELS.get(method)
    predicted = fn(problem, options, batch) if fn is not None else options.time_limit_s
    return min(predicted, options.time_limit_s)


def reach_seconds(query_s: float, directions: int, options: Options) -> float:
    """Predicted seconds of a reach set whose one-point query (its method, options) costs ``query_s``:
    the anchor and ``directions`` rays of bisection."""
    return min(query_s * (5 + _RAY_EVALUATIONS * directions), options.time_limit_s)
