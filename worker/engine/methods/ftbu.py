"""``ftbu``: the certified Fourier-transform-based underapproximation (the default method).

An open-loop input sequence optimized on common random numbers and certified on independent
ones (:mod:`worker.engine.solvers.ftbu`); for a non-Gaussian disturbance, by sampling
(:mod:`worker.engine.estimators.sampled`).
"""

from __future__ import annotations

from typing import Any

from ..model.belief import InitialState
from ..model.disturbances import Gaussian
from ..model.options import Options
from ..model.problem import Problem
from ..model.sets import intervals_of
from ..support import costs
from ..support.batch import Plans
from ..support.sizes import FLOAT, MAX_ROWS, Need, point_set_bytes, pow2, precompute_bytes, tube_rows
from . import chance
from .registry import Method, Progress, Solved, register

SAMPLING = frozenset({"confidence", "seed", "tolerance", "randomizations", "optimizer_points", "min_points",
                      "max_points", "max_iterations", "mc_samples"})
"""The options of a sampled certificate (FTBU's and the affine policies')."""


def _sampled(problem: Problem) -> list[Need]:
    """Sampled FTBU: the optimizer's trajectories (draws and row values) and a certification chunk."""
    from ..estimators.sampled import CHUNK, OPT_SAMPLES
    Q, Np = sum(tube_rows(problem)), problem.horizon * problem.p
    return [Need("system", "sampled trajectories (20,000 x (tube rows + horizon x p)) and the "
                 "precomputation of the Gaussian warm start",
                 FLOAT * (OPT_SAMPLES + CHUNK) * (2 * Q + Np) + precompute_bytes(problem))]


def memory(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """The precomputation, the optimizer's point set with its gradients and the certification pilot
    (Gaussian; a belief past the prioritized estimator's rows is sampled too); the sampled trajectories
    otherwise."""
    if not isinstance(problem.system.disturbance, Gaussian):
        return _sampled(problem)
    extra: list[Need] = []
    rows = sum(tube_rows(problem)) + (0 if problem.initial_set is None else
                                      intervals_of(problem.initial_set).C.shape[0])
    if beliefs and rows > MAX_ROWS:
        extra = [Need("x0", f"a belief with more than {MAX_ROWS} stacked rows is sampled: " + nd.what, nd.bytes)
                 for nd in _sampled(problem)]
    dim = problem.horizon * problem.p
    R = options.randomizations
    opt = pow2(options.optimizer_points)
    gradient = FLOAT * problem.horizon * problem.m * opt * R
    pilot = point_set_bytes(dim, 4 * pow2(options.min_points), R)
    return [*extra, *chance.memory(problem, options, batch),
            Need("options.optimizer_points", "the optimizer's point set and gradients "
                 "(randomizations x optimizer_points x horizon x p)", point_set_bytes(dim, opt, R) + gradient),
            Need("options.min_points", "the certification pilot point set "
                 "(randomizations x 4 min_points x horizon x p)", pilot)]


def _solve(problem: Problem, x0s: list[InitialState], options: Options, given: Plans, policy: Any,
           progress: Progress | None) -> Solved:
    from ..solvers.ftbu import solve_open_loop
    return Solved(*solve_open_loop(problem, x0s, options, given, progress))


METHOD = register(Method(
    name="ftbu",
    summary="Certified sampled bound for an optimized open-loop input sequence (every disturbance type).",
    options=frozenset({"time_limit_s", "simultaneous"}) | SAMPLING,
    beliefs=True,
    reach_options=frozenset({"time_limit_s"}) | SAMPLING - {"mc_samples"},
    solve=_solve,
    memory=memory,
    cost=costs.ftbu,
    order=0,
))
