"""Break a certificate on purpose and check that the tests notice (issues 9 and 21).

    python -m bench.mutations                 # every mutation, each with its targeted tests
    python -m bench.mutations --only affine   # those whose name contains "affine"
    python -m bench.mutations --list          # names, files and tests, nothing run
    python -m bench.mutations --full          # the whole default suite (pytest -q) per mutation: slow
    python -m bench.mutations -v              # also print which tests failed (the reason for each kill)

Each mutation is a text replacement in one engine or service file.  It is applied to a
temporary copy of the tree (``git ls-files`` of this checkout, with uncommitted edits), and
the mutation's targeted tests run there (``python -m pytest -q -x -p no:cacheprovider``,
``PYTHONPATH`` = the copy).  "killed": the tests failed; "SURVIVED": they passed on broken
code; "n/a": the text to replace is no longer in the file (the code moved: update the entry).
The unmutated copy runs the same tests first, so a failure there is reported as such, not as a
kill.  The exit status is 1 when any mutation survived or did not apply.

The list, and which tests kill each mutation, is in docs/certificates.md ("Mutations the tests
kill"); keep the two in step.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str
    path: str
    edits: tuple[tuple[str, str], ...]      # (text that must occur exactly once, its replacement)
    tests: tuple[str, ...]                   # pytest node ids or files


AFFINE = "worker/engine/solvers/affine.py"
REACH = "worker/engine/reach.py"
FTBU = "worker/engine/solvers/ftbu.py"
DENSE = "worker/engine/estimators/dense.py"
DP = "worker/engine/solvers/dp.py"
FANOUT = "service/fanout.py"

MUTATIONS: tuple[Mutation, ...] = (
    # --- issue 9: the open-loop certificate and the DP ---------------------------------------
    Mutation("ftbu-no-margin", "the RQMC estimate returned as the bound (no margin)", FTBU,
             (("return final, max(0.0, final.value - margin), limit, per_point",
               "return final, final.value, limit, per_point"),),
             ("tests/test_coverage.py::test_rqmc_margin_is_t_times_se_plus_unseen_share",)),
    Mutation("ftbu-half-margin", "half the RQMC margin", FTBU,
             (("return final, max(0.0, final.value - margin), limit, per_point",
               "return final, max(0.0, final.value - 0.5 * margin), limit, per_point"),),
             ("tests/test_coverage.py::test_rqmc_margin_is_t_times_se_plus_unseen_share",)),
    Mutation("ftbu-optimizer-points", "the final set is the optimizer's stream", FTBU,
             (("final = estimate_points(f, points, _FINAL_STREAM,",
               "final = estimate_points(f, points, _OPT_STREAM,"),),
             ("tests/test_coverage.py::test_rqmc_certificate_uses_points_the_optimizer_never_saw",)),
    Mutation("ftbu-shared-stream", "the final stream number is the optimizer's", FTBU,
             (("_OPT_STREAM, _PILOT_STREAM, _PILOT2_STREAM, _FINAL_STREAM, _REPORT_STREAM = 0, 1, 2, 3, 4",
               "_OPT_STREAM, _PILOT_STREAM, _PILOT2_STREAM, _FINAL_STREAM, _REPORT_STREAM = 0, 1, 2, 0, 4"),),
             ("tests/test_coverage.py::test_rqmc_certificate_uses_points_the_optimizer_never_saw",)),
    Mutation("dp-no-safe-mask", "the safe-set mask dropped at one intermediate DP step", DP,
             (("stepped = _step(Vb, weight, grid,",
               "stepped = _step(Vb, weight if k != 2 else np.ones(grid.counts), grid,"),),
             ("tests/test_dp.py",)),
    Mutation("dp-error-1e-4", "every DP kernel mass 1e-4 low", DP,
             (("    return w / w.sum()\n", "    return w / w.sum() * (1.0 - 1e-4)\n"),),
             ("tests/test_dp_kernel.py",)),
    # --- issue 21: affine feedback, reach sets, exact checks, the DP kernel, split batches -----
    Mutation("affine-no-union-bound", "both affine certificates at the full confidence", AFFINE,
             (("conf = 1.0 - alpha / 2 if (use_sat and use_joint) else options.confidence",
               "conf = options.confidence"),),
             ("tests/test_affine_certificate.py::test_each_certificate_gets_its_share_of_the_risk",)),
    Mutation("affine-joint-full-confidence", "the joint certificate at c while both run", AFFINE,
             (("jb = joint_bound(pre, problem, x0, policy, half,",
               "jb = joint_bound(pre, problem, x0, policy, options,"),),
             ("tests/test_affine_certificate.py::test_the_confidence_each_certificate_is_computed_at",)),
    Mutation("affine-saturated-full-confidence", "the saturated certificate at c while both run", AFFINE,
             (("_saturated_bound(problem, x0, flown, options, conf,",
               "_saturated_bound(problem, x0, flown, options, options.confidence,"),),
             ("tests/test_affine_certificate.py::test_the_confidence_each_certificate_is_computed_at",)),
    Mutation("affine-validation-draws", "the saturated certificate on the validation trajectories", AFFINE,
             (("np.random.SeedSequence([options.seed, _SAT_STREAM, index])",
               "np.random.SeedSequence([options.seed, _VAL_STREAM])"),),
             ("tests/test_affine_certificate.py::test_saturated_certificate_draws_fresh_trajectories",)),
    Mutation("affine-search-draws", "the saturated certificate on the search's trajectories", AFFINE,
             (("np.random.SeedSequence([options.seed, _SAT_STREAM, index])",
               "np.random.SeedSequence([options.seed, _OPT_STREAM])"),),
             ("tests/test_affine_certificate.py",)),
    Mutation("reach-vertex-confidence", "each vertex certified at c instead of 1 - (1 - c)/K", REACH,
             (("confidence=vertex_confidence(options.confidence, count))", "confidence=options.confidence)"),),
             ("tests/test_reach_certificate.py",)),
    Mutation("reach-no-final-certificate", "vertices keep the bisection's search score", REACH,
             (("if (final.lower_bound or 0.0) >= threshold:", "if best.score >= threshold:"),
              ("float(final.lower_bound or 0.0), final.bound_source,", "best.score, \"sampled\",")),
             ("tests/test_reach_certificate.py",)),
    Mutation("dense-no-shrink", "exact checks past the noise rank without the 9-sd shrink", DENSE,
             (("slack = _SHRINK_SD * math.sqrt(max(c[k, k], _RESIDUAL_FLOOR))", "slack = 0.0"),),
             ("tests/test_exact_checks.py",)),
    Mutation("dp-kernel-unnormalized", "separable DP kernel masses not normalized", DP,
             (("    return w / w.sum()\n", "    return w\n"),),
             ("tests/test_dp_kernel.py",)),
    Mutation("dp-general-kernel-unnormalized", "general (correlated) DP kernel not normalized", DP,
             (("(full / full.sum()).reshape(shape)", "full.reshape(shape)"),),
             ("tests/test_dp_kernel.py",)),
    Mutation("split-completion-order", "a split batch's parts merged in completion order", FANOUT,
             (("        for i, t in enumerate(tasks):\n"
               "            raws.append(t.future.result())       # the first failure fails the whole batch\n"
               "            runner.finished(i)\n",
               "        from concurrent.futures import as_completed\n"
               "        index = {t.future: i for i, t in enumerate(tasks)}\n"
               "        for f in as_completed(index):\n"
               "            raws.append(f.result())\n"
               "            runner.finished(index[f])\n"),),
             ("tests/test_split_order.py",)),
)


def _copy_tree(dest: Path) -> None:
    """The checkout's tracked and new files (as they are on disk) under ``dest``."""
    listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout.splitlines()
    for rel in listed:
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _apply(tree: Path, m: Mutation) -> bool:
    path = tree / m.path
    text = path.read_text()
    for old, new in m.edits:
        if text.count(old) != 1:
            return False
        text = text.replace(old, new)
    path.write_text(text)
    return True


def _run_tests(tree: Path, tests: tuple[str, ...], full: bool) -> tuple[bool, float, str]:
    """(passed, seconds, the tail of the output)."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *([] if full else tests)]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    lines = (done.stdout + done.stderr).strip().splitlines()
    failed = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    return done.returncode == 0, time.perf_counter() - t0, "\n".join(failed or lines[-3:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.mutations", description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=[], help="mutations whose name contains any of these")
    ap.add_argument("--list", action="store_true", help="print the mutations and their tests, run nothing")
    ap.add_argument("--full", action="store_true", help="run the whole default suite, not the targeted tests")
    ap.add_argument("-v", "--verbose", action="store_true", help="print the failing tests of each kill")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTATIONS if not args.only or any(s in m.name for s in args.only)]
    if args.list:
        for m in chosen:
            print(f"{m.name:32s} {m.path:36s} {' '.join(m.tests)}\n{'':32s} {m.what}")
        return 0
    bad = 0
    with tempfile.TemporaryDirectory(prefix="mutations-") as tmp:
        base = Path(tmp) / "clean"
        base.mkdir()
        _copy_tree(base)
        tests = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
        ok, secs, tail = _run_tests(base, tests, args.full)
        print(f"{'(unmutated)':32s} {'passes' if ok else 'FAILS'} {secs:6.1f} s", flush=True)
        if not ok:
            print(tail)
            return 2
        for m in chosen:
            tree = Path(tmp) / m.name
            shutil.copytree(base, tree)
            if not _apply(tree, m):
                print(f"{m.name:32s} n/a    (text not found in {m.path})", flush=True)
                bad += 1
                continue
            passed, secs, tail = _run_tests(tree, m.tests, args.full)
            print(f"{m.name:32s} {'SURVIVED' if passed else 'killed':8s} {secs:6.1f} s  {m.what}", flush=True)
            if not passed and args.verbose:
                print("    " + tail.replace("\n", "\n    ")[:2000], flush=True)
            bad += passed
            shutil.rmtree(tree, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
