"""Method ``affine``: each certificate gets its share of the risk and draws its own trajectories.

The numbers are recomputed here from what the result reports (estimate, samples, std_error)
with scipy, not taken from the engine: the saturated loop's bound is the exact Clopper-Pearson
bound of its hit count, the joint event's the RQMC margin of docs/certificates.md.  When both
certificates run, each must be at confidence 1 - (1 - c)/2 (so that the larger of the two holds
at c); when one runs, at c.  Spies on both certificate functions record the confidence each is
asked for, so the one not reported is checked too.  A spy on the closed-loop simulations shows
that the saturated certificate's normals are fresh: none was simulated before (search, validation).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import pytest
from scipy import stats

from worker import Options, solve
from worker.engine.solvers import affine
from worker.testing.exact import closed_loop_1d, closed_loop_problem

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

X0 = np.array([0.3])
ROUNDING = 1e-12          # the certificates subtract a few ulps per factor; far below every gap tested


def _risk_share(res) -> float:
    """The confidence the returned certificate must have been computed at (the message says whether
    both certificates ran; the union bound then halves the risk of each)."""
    return 0.5 if "both certificates" in (res.message or "") else 1.0


def _check_confidence(res, confidence: float) -> None:
    c = 1.0 - (1.0 - confidence) * _risk_share(res)
    n, est = int(res.samples), float(res.estimate)
    if res.bound_source == "saturated_mc":
        hits = round(est * n)
        assert res.lower_bound == pytest.approx(stats.beta.ppf(1.0 - c, hits, n - hits + 1), abs=1e-12)
    else:
        assert res.bound_source == "joint"
        R = Options().randomizations
        bound = est * (1.0 - np.log(1.0 / (1.0 - c)) / n) - stats.t.ppf(c, R - 1) * float(res.std_error)
        assert bound - 1e-9 <= res.lower_bound <= bound + ROUNDING, (res.lower_bound, bound, c)


@pytest.mark.parametrize("u_max", [5.0, 0.5])
def test_each_certificate_gets_its_share_of_the_risk(u_max: float) -> None:
    """u_max = 5: the inputs never saturate, the joint event is the saturated loop's event, so both
    certificates run (each at 1 - (1 - c)/2).  u_max = 0.5: saturation is frequent, the saturated
    loop's certificate runs alone, at c."""
    problem = closed_loop_problem(u_max)
    both = 0
    for seed in (1, 2):
        res = solve(problem, X0, "affine", Options(seed=seed, confidence=0.9, tolerance=0.01,
                                                   time_limit_s=30.0)).results[0]
        assert res.policy is not None and np.any(res.policy["feedback"])     # feedback was chosen
        _check_confidence(res, 0.9)
        both += _risk_share(res) < 1.0
    assert both == (2 if u_max == 5.0 else 0)


@pytest.mark.parametrize("u_max", [5.0, 0.5])
def test_the_confidence_each_certificate_is_computed_at(monkeypatch: pytest.MonkeyPatch, u_max: float) -> None:
    """Both certificates, not only the one reported: spies on the joint-event bound and the
    Clopper-Pearson bound record the confidence each was asked for."""
    asked: dict[str, list[float]] = {"joint": [], "saturated_mc": []}
    joint, cp = affine.joint_bound, affine.clopper_pearson_lower

    def spy_joint(*args: Any, **kwargs: Any) -> Any:
        asked["joint"].append(inspect.signature(joint).bind(*args, **kwargs).arguments["options"].confidence)
        return joint(*args, **kwargs)

    def spy_cp(*args: Any, **kwargs: Any) -> Any:
        asked["saturated_mc"].append(inspect.signature(cp).bind(*args, **kwargs).arguments["confidence"])
        return cp(*args, **kwargs)
    monkeypatch.setattr(affine, "joint_bound", spy_joint)
    monkeypatch.setattr(affine, "clopper_pearson_lower", spy_cp)
    res = solve(closed_loop_problem(u_max), X0, "affine", Options(seed=1, confidence=0.9, tolerance=0.01,
                                                                  time_limit_s=30.0)).results[0]
    assert np.any(res.policy["feedback"])
    if u_max == 5.0:         # both run: the union bound gives each half the risk
        assert asked["joint"] == [pytest.approx(0.95, abs=1e-15)]
        assert asked["saturated_mc"] == [pytest.approx(0.95, abs=1e-15)]
    else:                    # the saturated loop's alone: the whole risk
        assert asked["joint"] == [] and asked["saturated_mc"] == [pytest.approx(0.9, abs=1e-15)]


def test_saturated_certificate_draws_fresh_trajectories(monkeypatch: pytest.MonkeyPatch) -> None:
    """The trajectories behind the returned estimate were simulated for it alone: the last
    simulations, n trajectories in all, whose normals appear in no earlier simulation of the solve
    (the search's common draws, the validation draws)."""
    simulated: list[tuple[np.ndarray, int]] = []
    real = affine.hits

    def spy(*args: Any, **kwargs: Any) -> Any:
        out = real(*args, **kwargs)
        Z = inspect.signature(real).bind(*args, **kwargs).arguments["Z"]
        simulated.append((np.array(Z, copy=True), int(out[0].sum())))    # copied: buffers are reused
        return out
    monkeypatch.setattr(affine, "hits", spy)
    res = solve(closed_loop_problem(0.5), X0, "affine", Options(seed=3, confidence=0.9, tolerance=0.01,
                                                                time_limit_s=30.0)).results[0]
    assert res.bound_source == "saturated_mc"
    n, hits = int(res.samples), round(float(res.estimate) * int(res.samples))
    cert, rows = [], 0
    for Z, k in reversed(simulated):         # the certificate: the last simulations, n trajectories in all
        if rows >= n:
            break
        cert.append((Z, k))
        rows += len(Z)
    assert rows == n and sum(k for _, k in cert) == hits
    earlier = simulated[:len(simulated) - len(cert)]
    assert earlier, "no search or validation simulations seen"
    # one normal vector per trajectory and step: a stream shared with an earlier draw (even at another
    # sample count, which lays the same normals out differently) shows up here
    seen = {z.tobytes() for Z, _ in earlier for z in Z.reshape(-1, Z.shape[-1])}
    shared = sum(z.tobytes() in seen for Z, _ in cert for z in Z.reshape(-1, Z.shape[-1]))
    assert shared == 0, f"{shared} normals of the certificate were used before it"


@pytest.fixture(scope="module")
def dp_values() -> dict[float, float]:
    """V*(x0) by grid DP (an upper bound for every policy), per input bound."""
    return {u: float(solve(closed_loop_problem(u), X0, "dp", Options(grid_spacing=0.005,
                                                                    input_spacing=0.01)).results[0].value)
            for u in (5.0, 0.5)}


@pytest.mark.parametrize("u_max", [5.0, 0.5])
def test_affine_estimate_never_exceeds_the_dp_value(u_max: float, dp_values: dict[float, float]) -> None:
    """An estimate on fresh draws is unbiased for the policy's probability, which no policy pushes
    above V*: an estimate above V* (+ the DP's grid error and 4 standard errors) comes from reused draws."""
    res = solve(closed_loop_problem(u_max), X0, "affine", Options(seed=4, confidence=0.9, tolerance=0.01,
                                                                  time_limit_s=30.0)).results[0]
    assert res.estimate <= dp_values[u_max] + 2e-3 + 4.0 * float(res.std_error), (res.estimate, dp_values[u_max])


def test_dp_value_is_the_quadrature_of_its_own_first_step() -> None:
    """Guards the ceiling above: the 1-D DP value is at least the exact value of a good affine policy."""
    offsets, K = np.array([[-0.3], [0.0], [0.0]]), np.zeros((3, 3))
    K[1, 0], K[2, 0], K[2, 1] = -1.0, -1.0, -1.0
    exact = closed_loop_1d(offsets, K, u_max=5.0)
    dp = solve(closed_loop_problem(5.0), X0, "dp", Options(grid_spacing=0.005, input_spacing=0.01)).results[0]
    assert exact <= dp.value + 2e-3
