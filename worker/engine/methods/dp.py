"""``dp``: grid dynamic programming (the paper's baseline), n <= 4 and bounded sets.

An approximation of the closed-loop optimum, not a certified bound; the numerics are in
:mod:`worker.engine.solvers.dp`.  A batch shares one DP solve, so it is never split.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..model.belief import InitialState
from ..model.options import Options
from ..model.problem import Problem
from ..support import costs
from ..support.batch import Plans
from ..support.sizes import JSON_NUMBER_BYTES, Need
from .registry import Count, Method, Progress, Solved, register, result_bytes


def memory(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """The DP's grids and its input grid (as :func:`worker.engine.solvers.dp.plan` sizes them)."""
    from ..solvers.dp import plan
    return [Need("options.grid_spacing", "the DP grids (cells x work arrays) and its input grid",
                 plan(problem, options).nbytes)]


def result_size(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """The results, and the value function when asked for."""
    out = result_bytes(problem, batch, beliefs)
    if options.return_value_function:
        from ..solvers.dp import plan
        counts = plan(problem, options).grid.counts
        cells = counts[0] * (counts[1] if len(counts) > 1 else 1)
        out.append(Need("options.return_value_function", f"the value function on {cells:,} grid points",
                        JSON_NUMBER_BYTES * (cells + sum(counts))))
    return out


def counts(problem: Problem, options: Options) -> list[Count]:
    """The grids' sizes (:class:`InvalidProblem` for unbounded sets, n > 4 or unusable spacings)."""
    from ..solvers.dp import plan
    pl = plan(problem, options)
    return [Count("options.grid_spacing", "the DP grid's cells (padded by the disturbance kernel)", pl.grid.cells,
                  "max_dp_cells"),
            Count("options.input_spacing", "the DP input grid's points", math.prod(pl.ucounts), "max_dp_inputs")]


def _solve(problem: Problem, x0s: list[InitialState], options: Options, given: Plans, policy: Any,
           progress: Progress | None) -> Solved:
    from ..solvers.dp import solve_dp
    results, grid, hit, pre_s = solve_dp(problem, np.array(x0s), options, progress)
    return Solved(results, hit, pre_s, grid)


METHOD = register(Method(
    name="dp",
    summary="Grid dynamic programming (n <= 4, bounded sets): the closed-loop optimum approximated on a grid, "
            "not a certified bound.",
    options=frozenset({"time_limit_s", "grid_spacing", "input_spacing", "disturbance_sigmas",
                       "return_value_function"}),
    computes="policy",
    splittable=False,
    bounded_sets=True,
    solve=_solve,
    memory=memory,
    cost=costs.dp,
    result_size=result_size,
    counts=counts,
    order=2,
))
