"""worker.engine.support.precompute: the per-problem matrices against a dense construction written here."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.model.disturbances import Gaussian
from worker.engine.model.problem import Problem, System, TimeLimitExceeded
from worker.engine.model.sets import Box, Polytope, intervals_of
from worker.engine.support.precompute import cached_precompute, precompute

N, n, m, p = 4, 3, 2, 2
rng = np.random.default_rng(5)
As = [np.eye(n) + 0.1 * rng.normal(size=(n, n)) for _ in range(N)]     # time-varying
Bs = [rng.normal(size=(n, m)) for _ in range(N)]
Fs = [rng.normal(size=(n, p)) for _ in range(N)]
COV = np.array([[0.02, 0.005], [0.005, 0.01]])
MU = np.array([0.1, -0.2])
TUBE = (Box(-np.ones(n), np.ones(n)), Polytope(rng.normal(size=(4, n)), np.ones(4)),
        Box(-2 * np.ones(n), 2 * np.ones(n)), Polytope([[1.0, 1.0, 0.0], [0.0, -1.0, 1.0]], [0.5, 0.5]))
PROBLEM = Problem(System(np.array(As), np.array(Bs), Gaussian(MU, COV), F=np.array(Fs)), N,
                  Box(-np.ones(m), np.ones(m)), TUBE)


def _dense() -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Per step k: d x_k / d x0, d x_k / d U, the constant mean and the covariance, by explicit sums."""
    Phi, Psi, const, cov = [], [], [], []
    for k in range(N):
        def transition(j: int, k: int = k) -> np.ndarray:      # A_k ... A_{j+1}: the map from x_{j+1} to x_{k+1}
            T = np.eye(n)
            for i in range(j + 1, k + 1):
                T = As[i] @ T
            return T
        Phi.append(transition(-1))
        Psi.append(np.hstack([transition(j) @ Bs[j] if j <= k else np.zeros((n, m)) for j in range(N)]))
        const.append(sum(transition(j) @ Fs[j] @ MU for j in range(k + 1)))
        cov.append(sum(transition(j) @ Fs[j] @ COV @ Fs[j].T @ transition(j).T for j in range(k + 1)))
    return Phi, Psi, const, cov


def test_stacked_rows_match_the_dense_construction() -> None:
    pre = precompute(PROBLEM)
    Phi, Psi, const, cov = _dense()
    for k in range(N):
        assert np.allclose(pre.mean_x0[k], Phi[k]) and np.allclose(pre.mean_U[k], Psi[k])
        assert np.allclose(pre.mean_c[k], const[k])
        G = pre.steps[k].GQ
        assert np.allclose(G @ G.T, Fs[k] @ COV @ Fs[k].T)        # a square root in whitened coordinates
    C = [intervals_of(s).C for s in TUBE]
    assert np.allclose(pre.rows.x0_map, np.vstack([C[k] @ Phi[k] for k in range(N)]))
    assert np.allclose(pre.rows.U_map, np.vstack([C[k] @ Psi[k] for k in range(N)]))
    assert np.allclose(pre.rows.const, np.concatenate([C[k] @ const[k] for k in range(N)]))
    std = np.concatenate([np.sqrt(np.diag(C[k] @ cov[k] @ C[k].T)) for k in range(N)])
    assert np.allclose(pre.rows.std, std)
    assert pre.dim == N * p


def test_the_cache_returns_the_same_precomputation_and_a_deadline_stops_it() -> None:
    first, _ = cached_precompute(PROBLEM)          # a hit or a miss, depending on the tests run before
    again, hit2 = cached_precompute(PROBLEM)
    assert again is first and hit2 and first.key == PROBLEM.key()
    other = Problem(System(np.array(As), np.array(Bs), Gaussian(MU, 2 * COV), F=np.array(Fs)), N,
                    PROBLEM.input_set, TUBE)
    assert other.key() != PROBLEM.key() and cached_precompute(other)[0] is not first
    with pytest.raises(TimeLimitExceeded):
        precompute(PROBLEM, deadline=0.0)
