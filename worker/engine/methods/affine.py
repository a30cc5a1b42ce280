"""``affine``: a certified affine disturbance-feedback policy (Gaussian disturbances).

Its open-loop start is an FTBU solve, so it reads FTBU's options; the numerics are in
:mod:`worker.engine.solvers.affine`.
"""

from __future__ import annotations

from typing import Any

from ..model.belief import InitialState
from ..model.options import Options
from ..model.problem import Problem
from ..model.sets import intervals_of
from ..support import costs
from ..support.batch import Plans
from ..support.sizes import FLOAT, JSON_NUMBER_BYTES, MAX_ROWS, Need, tube_rows
from . import ftbu
from .registry import Method, Progress, Solved, register, result_bytes


def memory(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """FTBU's start plus the search's trajectories, the policy and the joint event's stacked rows; a belief
    adds its initial states (n per trajectory), the initial-state feedback (N m x n, also among L-BFGS-B's
    variables), and K_0's rows and x0's n columns to the joint event."""
    from ..solvers.affine import CHUNK, VAL_SAMPLES
    N, n, m, p = problem.horizon, problem.n, problem.m, problem.p
    q0 = intervals_of(problem.initial_set).C.shape[0] if beliefs and problem.initial_set is not None else 0
    R = sum(tube_rows(problem)) + N * m + q0
    x0 = n if beliefs else 0
    # the lower-triangular K (half of (N m) x (N n)) as L-BFGS-B's variables: its 10 correction pairs and
    # workspace (~25 copies of the variables), plus K, its gradient and the best policy in full
    policy = 16 * (N * m) * (N * n + x0)
    trajectories = 4 * max(VAL_SAMPLES, CHUNK) * (N * (n + m + p) + 2 * x0)
    joint = 3 * R * R + 2 * R * (N * (n + p) + x0) + (N * n) ** 2 if R <= MAX_ROWS else 0
    return [*ftbu.memory(problem, options, batch, beliefs),
            Need("horizon", "the affine search: feedback matrix (horizon m x horizon n) and simulated "
                 "trajectories", FLOAT * (policy + trajectories)),
            Need("horizon", "the joint event's stacked-row covariance", FLOAT * joint)]


def result_size(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    """The results, each with its policy's feedback matrix (and for a belief its initial-state feedback)."""
    N, n, m = problem.horizon, problem.n, problem.m
    feedback = JSON_NUMBER_BYTES * N * m * (N * n + (n if beliefs else 0))
    return [*result_bytes(problem, batch, beliefs),
            Need("horizon", "the policies (a feedback matrix of (horizon m) x (horizon n) numbers per "
                 "initial state" + (", and horizon m x n on the initial state for a belief)" if beliefs else ")"),
                 batch * feedback)]


def _solve(problem: Problem, x0s: list[InitialState], options: Options, given: Plans, policy: Any,
           progress: Progress | None) -> Solved:
    from ..solvers.affine import solve_affine
    return Solved(*solve_affine(problem, list(x0s), options, progress, policy))


METHOD = register(Method(
    name="affine",
    summary="A certified affine disturbance-feedback policy (Gaussian disturbances).",
    options=frozenset({"time_limit_s"}) | ftbu.SAMPLING,
    disturbances=frozenset({"gaussian"}),
    computes="policy",
    beliefs=True,
    given_policy=True,
    solve=_solve,
    memory=memory,
    cost=costs.affine,
    result_size=result_size,
    order=3,
))
