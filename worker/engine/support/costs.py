"""What a request will cost a worker, in seconds, predicted before it runs.

The service gives every request a lane by this figure (interactive below about
half a second, bulk above: docs/operations.md) and refines it per method from
the times the workers report.  Each method declares its model
(the ``seconds`` of its :class:`~worker.engine.methods.registry.Method`), as it declares
its memory estimate; a new method adds one function here.

The constants were measured on the double integrator and chains of integrators
(n = 2..40, N = 10..50) on a 2-core machine; the figures are orders of magnitude
(what decides a lane), not promises.  An anytime method never runs much past its
``time_limit_s``, so every prediction is capped by it.
"""

from __future__ import annotations

from ..model.disturbances import Gaussian
from ..model.problem import Options, Problem

__all__ = ["affine", "chance", "dp", "ftbu", "reach_seconds"]

_POINT_S = 0.006          # a warm FTBU query of a small system (the double integrator: ~8 ms idle)
_PER_N2N_S = 1.7e-5       # and its growth with n^2 N (the n = 40, N = 10 chain: ~0.27 s)
_CHANCE_SHARE = 0.4       # Boole's bound alone costs about this share of an FTBU query
_SAMPLED_FACTOR = 4.0     # non-Gaussian disturbances: sampled trajectories instead of the exact estimators
_AFFINE_POINT_S = 1.0     # the affine search, validation and certificates of one small problem
_MC_ENTRY_S = 2e-8        # the Monte Carlo check: per simulated state entry (samples x N x n)
_DP_CELL_INPUT_S = 2e-8   # one grid cell interpolated for one input, per step
_RAY_EVALUATIONS = 12     # FTBU evaluations along one reach-set ray (bisection to its tolerance)

def _point_s(problem: Problem) -> float:
    """One warm FTBU query."""
    base = _POINT_S + _PER_N2N_S * problem.n ** 2 * problem.horizon
    return base if isinstance(problem.system.disturbance, Gaussian) else _SAMPLED_FACTOR * base


def _monte_carlo_s(problem: Problem, options: Options, batch: int) -> float:
    return batch * options.mc_samples * problem.horizon * problem.n * _MC_ENTRY_S


def ftbu(problem: Problem, options: Options, batch: int) -> float:
    """Predicted seconds of ``batch`` FTBU queries."""
    return min(batch * _point_s(problem) + _monte_carlo_s(problem, options, batch), options.time_limit_s)


def chance(problem: Problem, options: Options, batch: int) -> float:
    """Predicted seconds of ``batch`` Boole's-bound queries."""
    return min(batch * _CHANCE_SHARE * _point_s(problem) + _monte_carlo_s(problem, options, batch),
               options.time_limit_s)


def affine(problem: Problem, options: Options, batch: int) -> float:
    """Predicted seconds of ``batch`` affine-feedback queries."""
    return min(batch * (_AFFINE_POINT_S + 50 * _point_s(problem)) + _monte_carlo_s(problem, options, batch),
               options.time_limit_s)


def dp(problem: Problem, options: Options, batch: int) -> float:
    """Predicted seconds of a DP solve (its grid, inputs and steps; the batch costs nothing more)."""
    from ..solvers.dp import plan
    pl = plan(problem, options)
    inputs = 1
    for c in pl.ucounts:
        inputs *= c
    return min(pl.grid.cells * problem.horizon * (inputs + 10) * _DP_CELL_INPUT_S, options.time_limit_s)


def reach_seconds(query_s: float, directions: int, options: Options) -> float:
    """Predicted seconds of a reach set whose one-point query (its method, options) costs ``query_s``:
    the anchor and ``directions`` rays of bisection."""
    return min(query_s * (5 + _RAY_EVALUATIONS * directions), options.time_limit_s)
