"""Plain Monte Carlo check of a plan: simulate, count, no cleverness.

Deliberately independent of the Genz estimator (it draws disturbances with
the problem's own sampler and tests membership with the original sets), so
tests and users can check every returned bound against it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..model.belief import Belief, InitialState, mean_of
from ..model.problem import Problem
from ..support import stop

__all__ = ["MonteCarlo", "monte_carlo"]

_CHUNK_ENTRIES = 1 << 21   # state entries simulated per chunk (samples x horizon x n): a chunk stays short


@dataclass(frozen=True)
class MonteCarlo:
    probability: float
    std_error: float
    samples: int


def monte_carlo(problem: Problem, x0: InitialState, U: np.ndarray, samples: int, seed: int = 0,
                chunk: int = 1 << 16, deadline: float | None = None) -> MonteCarlo:
    """Empirical P(x_k in K_k, k = 1..N) under the open-loop inputs ``U`` (N x m).

    A :class:`~worker.engine.model.belief.Belief` draws x0 per sample, which must then lie in the
    initial set.  Past ``deadline`` (``time.perf_counter()``) it stops after the current chunk and
    reports the samples drawn so far (at least one chunk).
    """
    belief = x0 if isinstance(x0, Belief) else None
    point = np.asarray(mean_of(x0), dtype=float)
    U = np.asarray(U, dtype=float)
    if belief is None and problem.initial_set is not None and not bool(problem.initial_set.contains(point)):
        return MonteCarlo(0.0, 0.0, samples)
    rng = np.random.default_rng(seed)
    hits = 0
    done = 0
    d = problem.system.disturbance
    chunk = max(256, min(chunk, _CHUNK_ENTRIES // (problem.horizon * problem.n)))   # a chunk stays short
    while done < samples and (done == 0 or not stop.past(math.inf if deadline is None else deadline)):
        size = min(chunk, samples - done)
        if belief is None:
            x = np.tile(point, (size, 1))
            ok = np.ones(size, dtype=bool)
        else:
            x = belief.sample(rng, size)
            ok = np.ones(size, dtype=bool) if problem.initial_set is None else problem.initial_set.contains(x)
        for k in range(problem.horizon):
            w = d.sample(rng, size)
            x = x @ problem.As[k].T + U[k] @ problem.Bs[k].T + w @ problem.Fs[k].T
            ok &= problem.tube[k].contains(x)
        hits += int(ok.sum())
        done += size
    p = hits / max(done, 1)
    return MonteCarlo(p, float(np.sqrt(p * (1.0 - p) / max(done, 1))), done)
