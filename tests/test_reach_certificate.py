"""Reach-set vertices: one fresh final certificate each, at confidence 1 - (1 - c)/K, and coverage.

The system is decoupled (diagonal dynamics, independent noise, boxes), so the probability of a
vertex's plan is the product of exact 1-D values (worker/testing/exact.py), and the construction's
certificates can be checked against the truth.  A spy on the FTBU solves the construction
makes shows which certificate each vertex carries: the test recomputes the RQMC margin at the
per-vertex confidence from that certificate's own estimate, std_error and samples, and checks
that its points (seed) are none of the search's.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from scipy import stats

from worker import Options
from worker.engine import reach
from worker.testing import exact

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

CASE = exact.reach_case()
K = 4


@dataclass
class _Call:
    x0: np.ndarray
    options: Options
    given: np.ndarray | None
    result: Any


def _spy(monkeypatch: pytest.MonkeyPatch) -> list[_Call]:
    """Every FTBU solve the construction makes (arguments taken by name, so their order may change)."""
    calls: list[_Call] = []
    real = reach.solve_open_loop
    signature = inspect.signature(real)

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        a = signature.bind(*args, **kwargs).arguments
        given = a.get("given")
        calls.append(_Call(np.array(a["x0s"], float).reshape(-1), a["options"],
                           None if given is None else np.array(given), out[0][0]))
        return out
    monkeypatch.setattr(reach, "solve_open_loop", spy)
    return calls


def _rqmc_bound(res: Any, confidence: float) -> float:
    """The documented margin at ``confidence`` from the certificate's own numbers (docs/certificates.md)."""
    n, est, R = int(res.samples), float(res.estimate), Options().randomizations
    return est * (1.0 - np.log(1.0 / (1.0 - confidence)) / n) - stats.t.ppf(confidence, R - 1) * float(res.std_error)


@pytest.mark.parametrize("confidence", [0.9, 0.99])
def test_each_vertex_has_one_fresh_final_certificate_at_the_vertex_confidence(
        monkeypatch: pytest.MonkeyPatch, confidence: float) -> None:
    calls = _spy(monkeypatch)
    rs = reach.reach_set(CASE.problem(), 0.6, directions=K, method="ftbu",
                         options=Options(seed=1, confidence=confidence, tolerance=5e-3, time_limit_s=60.0))
    assert rs.status == "ok" and len(rs.vertices) == K
    per_vertex = 1.0 - (1.0 - confidence) / K
    certified = [v for v in rs.vertices if v.bound_source != "boole"]
    assert len(certified) >= 2, [v.bound_source for v in rs.vertices]
    for v in certified:
        mine = [c for c in calls if c.given is not None and np.allclose(c.x0, v.x0, atol=1e-12)
                and np.array_equal(c.given, v.input_sequence) and c.result.lower_bound == v.lower_bound]
        assert len(mine) == 1, "the vertex's bound is not one final certificate of its plan"
        final = mine[0]
        assert final.options.confidence == pytest.approx(per_vertex, abs=1e-15)
        assert v.lower_bound <= _rqmc_bound(final.result, per_vertex) + 1e-12
        others = {c.options.seed for c in calls if c is not final and c.options.confidence != per_vertex}
        assert final.options.seed not in others, "the final certificate reuses the search's points"
        assert final.options.seed != Options(seed=1).seed


def test_vertex_coverage_few_seeds() -> None:
    c = exact.reach_coverage(CASE, 0.6, K, 0.9, 6)
    assert c.vertices.seeds == 6 * K
    assert c.sets.passed and c.vertices.passed, (c.sets, c.vertices)


@pytest.mark.slow
def test_vertex_coverage_over_seeds() -> None:
    """Within the binomial 99.9% limit of the nominal rates: per set 1 - c, per vertex (1 - c)/K."""
    c = exact.reach_coverage(CASE, 0.6, K, 0.9, 40)
    assert c.sets.passed and c.vertices.passed, (c.sets, c.vertices)
