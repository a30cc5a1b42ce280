"""``chance``: Boole's analytic bound on the failure events, maximized over the inputs (exact, no sampling)."""

from __future__ import annotations

from typing import Any

from ..model.belief import InitialState
from ..model.options import Options
from ..model.problem import Problem
from ..support import costs
from ..support.batch import Plans
from ..support.sizes import Need, precompute_bytes
from .registry import Method, Progress, Solved, register


def memory(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """The per-problem precomputation (Boole's bound needs nothing else of size)."""
    return [Need("system", "the per-problem precomputation (grows with n, m and the horizon)",
                 precompute_bytes(problem))]


def _solve(problem: Problem, x0s: list[InitialState], options: Options, given: Plans, policy: Any,
           progress: Progress | None) -> Solved:
    from ..solvers.ftbu import solve_open_loop
    return Solved(*solve_open_loop(problem, x0s, options, given, progress, boole_only=True))


METHOD = register(Method(
    name="chance",
    summary="Boole's analytic bound (exact: no sampling error; Gaussian disturbances).",
    options=frozenset({"time_limit_s", "max_iterations", "mc_samples", "seed"}),
    disturbances=frozenset({"gaussian"}),
    analytic=True,
    beliefs=True,
    # a reach set reports the confidence of the whole set (Boole's vertices hold with certainty), and samples nothing
    reach_options=frozenset({"time_limit_s", "max_iterations", "confidence"}),
    solve=_solve,
    memory=memory,
    cost=costs.chance,
    order=1,
))
