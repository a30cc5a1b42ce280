"""Coverage of the certified bounds against exact truths, every estimator path (issue 9).

    python -m bench.certificate_coverage [--seeds 200] [--jobs 2] [--only NAME ...] [--confidence 0.9 0.99]

A violation is a returned ``lower_bound`` above the exact probability of the
*returned* plan (worker/testing/exact.py: Gauss-Legendre density propagation, products
over decoupled coordinates).  A configuration passes when its violations are
consistent with the nominal rate 1 - confidence: at most the binomial 99.9%
upper limit (34 of 200 at 0.9, 8 of 200 at 0.99); the column "<=0.01" is the share of
bounds within 0.01 of the truth.  Sampled configurations use
``tolerance = 1e-2`` (Clopper-Pearson needs ~z^2 p (1-p) / tolerance^2 trajectories).
The affine rows check method ``affine``'s policy against the exact 1-D closed-loop quadrature (from a point or
a Gaussian belief about x0), the tracking rows a given tracking controller against its exact 1-D truth;
the reach-set rows check every vertex of a decoupled 2-D reach set (K = 4) against the product
of its exact 1-D values, per set at 1 - c and per vertex at (1 - c)/K.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time
from collections.abc import Callable

import numpy as np

import worker.engine.solvers.ftbu as ftbu
from worker.execution.threads import limit_blas_threads
from worker.testing import exact

Case = tuple[exact.Decoupled, np.ndarray | exact.GaussianStart, np.ndarray]

# name -> (case builder, plan given?, method, extra options, time-ordered estimator forced?, task deadline in s)
CONFIGS: dict[str, tuple[Callable[[], Case], bool, str, dict[str, float], bool, float | None]] = {}


def _add(name: str, build: Callable[[], Case], method: str = "ftbu", optimized: bool = True,
         time_ordered: bool = False, stop_s: float | None = None, **options: float) -> None:
    CONFIGS[f"{name} given"] = (build, True, method, options, time_ordered, stop_s)
    if optimized:
        CONFIGS[f"{name} optimized"] = (build, False, method, options, time_ordered, stop_s)


_add("prioritized n=10 (se~1e-9)", lambda: exact.gaussian_case(10, (0.05, 0.1), 0.5))
_add("prioritized n=3", lambda: exact.gaussian_case(3, (0.1, 0.15), 0.5))
_add("prioritized n=40", lambda: exact.gaussian_case(40, (0.05, 0.1), 0.6), optimized=False)
_add("prioritized singular n=2", lambda: exact.gaussian_case(2, (0.1, 0.15), 0.5, coupled_row=True))
_add("prioritized noise-free coordinate", exact.noise_free_case)
_add("time-ordered n=2", lambda: exact.gaussian_case(2, (0.1, 0.15), 0.5, coupled_row=True), time_ordered=True)
_add("belief n=3", exact.belief_case)
_add("belief boole n=3", exact.belief_case, method="chance")
_add("belief sampled laplace", lambda: _belief_scalar(exact.laplace(0.05, 0.2)), tolerance=1e-2)
_add("boole n=10", lambda: exact.gaussian_case(10, (0.05, 0.1), 0.5), method="chance")
_add("sampled laplace", lambda: exact.scalar_case(exact.laplace(0.05, 0.2), a=0.9), tolerance=1e-2)
_add("sampled uniform", lambda: exact.scalar_case(exact.uniform(-0.4, 0.5)), tolerance=1e-2)
_add("sampled student_t", lambda: exact.scalar_case(exact.student_t(0.0, 0.09, 3.0), a=0.9), tolerance=1e-2)
# final sets sized for seconds (tolerance 1e-5) and cut by the task's deadline: certified on the points finished
_add("cut final n=3", lambda: exact.gaussian_case(3, (0.1, 0.15), 0.5), optimized=False, stop_s=0.3,
     tolerance=1e-5, max_points=1 << 22)
_add("cut final n=10 (se~1e-9)", lambda: exact.gaussian_case(10, (0.05, 0.1), 0.5), optimized=False, stop_s=0.3,
     tolerance=1e-5, max_points=1 << 22)


# name -> coverage over (confidence, seeds) of the closed-loop and reach-set certificates (issue 21):
# one row per (label, coverage) returned
OTHERS: dict[str, Callable[[float, int], list[tuple[str, exact.Coverage]]]] = {
    "affine 1-D u=5 (both certificates)": lambda c, s: [("", exact.affine_coverage(5.0, c, s))],
    "affine 1-D u=0.5 (saturated mc)": lambda c, s: [("", exact.affine_coverage(0.5, c, s))],
    "affine 1-D belief u=5 (both)": lambda c, s: [("", exact.affine_coverage(5.0, c, s, exact.LOOP_BELIEF))],
    "affine 1-D belief u=0.5 (saturated mc)": lambda c, s: [("", exact.affine_coverage(0.5, c, s,
                                                                                      exact.LOOP_BELIEF))],
    "tracking 1-D given": lambda c, s: [("", exact.tracking_coverage(False, c, s))],
    "tracking 1-D belief given": lambda c, s: [("", exact.tracking_coverage(False, c, s,
                                                                         start=exact.TRACK_BELIEF))],
    "tracking 1-D belief linear given": lambda c, s: [("", exact.tracking_coverage(False, c, s, np.inf,
                                                                                exact.TRACK_BELIEF))],
    "reach-set 2-D K=4": lambda c, s: _reach(c, s),
}


def _reach(confidence: float, seeds: int) -> list[tuple[str, exact.Coverage]]:
    r = exact.reach_coverage(exact.reach_case(), 0.6, 4, confidence, seeds)
    return [(" sets", r.sets), (" vertices", r.vertices)]


def _belief_scalar(noise: exact.Noise) -> Case:
    """:func:`exact.scalar_case` from x0 ~ N(0.2, 0.15^2) (the sampled path draws x0 per trajectory)."""
    case, x0, U = exact.scalar_case(noise, a=0.9)
    return case, exact.GaussianStart(x0, np.array([0.15])), U


def _run(job: tuple[str, float, int]) -> str:
    name, conf, seeds = job
    limit_blas_threads()
    if name in OTHERS:
        return "\n".join(_line(name + label, conf, c) for label, c in OTHERS[name](conf, seeds))
    build, given, method, options, time_ordered, stop_s = CONFIGS[name]
    case, x0, U = build()
    prioritized = ftbu.prioritized
    if time_ordered:          # the fallback past MAX_ROWS rows, on a problem small enough to run
        ftbu.prioritized = lambda *args: None     # type: ignore[assignment]
    try:
        c = exact.coverage(case, x0, U if given else None, conf, seeds, method, options, stop_s)
    finally:
        ftbu.prioritized = prioritized            # type: ignore[assignment]
    return _line(name, conf, c)


def _line(name: str, conf: float, c: exact.Coverage) -> str:
    return (f"{name:<38} {conf:>5} {c.violations:>5}/{c.seeds:<5} {c.limit:>6} {'pass' if c.passed else 'FAIL':>6} "
            f"{c.close / c.seeds:>6.0%} {c.median_s * 1e3:>10.1f} ms  {','.join(sorted(c.sources))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--confidence", type=float, nargs="+", default=[0.9, 0.99])
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (one BLAS thread each)")
    ap.add_argument("--only", nargs="+", help="substrings of configuration names")
    args = ap.parse_args()
    names = [n for n in [*CONFIGS, *OTHERS] if not args.only or any(s in n for s in args.only)]
    print(f"{'configuration':<38} {'conf':>5} {'violations':>11} {'limit':>6} {'result':>6} {'<=0.01':>6} "
          f"{'median/query':>13}  sources", flush=True)
    start = time.perf_counter()
    jobs = [(n, conf, args.seeds) for n in names for conf in args.confidence]
    with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
        lines = [print(line, flush=True) or line for line in pool.imap(_run, jobs)]
    failed = sum("FAIL" in line for line in lines)
    print(f"{failed} configuration(s) failed; {time.perf_counter() - start:.0f} s in all ({args.jobs} processes)")


if __name__ == "__main__":
    main()
