"""Coordinate pattern search for a piecewise-constant objective (a hit count on fixed draws).

Used where gradients say nothing: the sampled FTBU's polish of a plan
(:mod:`worker.engine.estimators.sampled`) and the affine search's offsets for a polytope input set
(:mod:`worker.engine.solvers.affine`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..support import stop

__all__ = ["pattern_search"]


def pattern_search(x: np.ndarray, score: Callable[[np.ndarray], float], best: float, step: np.ndarray,
                   move: Callable[[np.ndarray, int], np.ndarray], halvings: int,
                   deadline: float) -> tuple[np.ndarray, float, bool]:
    """Maximize ``score`` over the entries of ``x`` (scored ``best``): +-``step`` per coordinate in turn, the
    first improvement taken, each trial mapped by ``move(trial, i)`` (a projection; a trial it maps back onto
    the current point is skipped); after a sweep with no improvement the step halves, ``halvings`` times.

    Returns ``(x, its score, timed out)``; past ``deadline`` the best point so far.
    """
    flat = x.ravel().copy()
    step = np.asarray(step, dtype=float).ravel()
    for _ in range(halvings):
        improved = True
        while improved:
            improved = False
            for i in range(flat.size):
                for sign in (1.0, -1.0):
                    if stop.past(deadline):
                        return flat.reshape(x.shape), best, True
                    trial = flat.copy()
                    trial[i] += sign * step[i]
                    trial = move(trial, i)
                    if np.array_equal(trial, flat):
                        continue
                    c = score(trial)
                    if c > best:
                        best, flat, improved = c, trial, True
                        break
        step = 0.5 * step
    return flat.reshape(x.shape), best, False
