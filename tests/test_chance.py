"""worker.engine.optimizers.chance: Boole's bound against an independent propagation of means and variances,
and against plain Monte Carlo of the same plan (a lower bound must be below the truth)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.stats import norm

from worker.engine.model.reference import X1, double_integrator
from worker.engine.optimizers.chance import boole_bound, maximize_boole
from worker.engine.support.precompute import precompute

DI = double_integrator()
PLAN = np.r_[-np.ones(9), 0.76][:, None]        # about the optimal open-loop plan from x1


def _boole_by_hand(x0: np.ndarray, U: np.ndarray) -> float:
    """1 - sum over steps and coordinates of P(x_k,i outside [lo, hi]), x_k ~ N(m_k, S_k) propagated here."""
    A, B, W = DI.As[0], DI.Bs[0], 0.01 * np.eye(2)
    m, S, total = x0.astype(float), np.zeros((2, 2)), 0.0
    for k in range(DI.horizon):
        m, S = A @ m + B @ U[k], A @ S @ A.T + W
        box = DI.tube[k]
        sd = np.sqrt(np.diag(S))
        total += float(np.sum(norm.cdf((box.lower - m) / sd) + norm.sf((box.upper - m) / sd)))
    return max(0.0, 1.0 - total)


def _monte_carlo(x0: np.ndarray, U: np.ndarray, runs: int = 100_000) -> float:
    rng = np.random.default_rng(11)
    x = np.tile(x0, (runs, 1))
    ok = np.ones(runs, bool)
    for k in range(DI.horizon):
        x = x @ DI.As[0].T + U[k] @ DI.Bs[0].T + rng.normal(0.0, 0.1, (runs, 2))
        ok &= DI.tube[k].contains(x)
    return float(ok.mean())


def test_boole_bound_matches_an_independent_propagation() -> None:
    pre = precompute(DI)
    for x0, U in ((X1, PLAN), (np.array([0.0, 0.0]), np.zeros((10, 1))), (-X1, -PLAN)):
        b = boole_bound(pre, x0, U)
        assert abs(b - _boole_by_hand(x0, U)) < 1e-12
        assert b <= _boole_by_hand(x0, U)                   # rounded down, never up


@pytest.mark.slow
def test_boole_bound_is_below_the_monte_carlo_truth_and_its_maximizer_improves_it() -> None:
    pre = precompute(DI)
    start = boole_bound(pre, X1, np.zeros((10, 1)))
    out, bound = maximize_boole(DI, pre, X1, time.perf_counter() + 30)
    assert DI.input_feasible(out.U)
    assert bound == boole_bound(pre, X1, out.U) >= start
    truth = _monte_carlo(X1, out.U)
    assert bound <= truth + 4 * np.sqrt(truth * (1 - truth) / 100_000)
