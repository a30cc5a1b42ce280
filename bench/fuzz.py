"""Schema-driven fuzzing of the service with schemathesis 4, in process (ASGI), against the committed
``openapi/openapi.json``: every response must match the document and none may be a 5xx.

The app runs with a real process pool and tight limits (small dimensions, horizon, batch and time
limit) so that every generated request that passes validation finishes in seconds.  ``tests/test_fuzz.py``
runs a few hundred cases; this script runs a longer campaign and prints the figures.

Usage: python -m bench.fuzz [--examples 200] [--max-seconds 600] [--seed 0]
"""

from __future__ import annotations

import argparse
import collections
import tempfile
import time
from pathlib import Path
from typing import Any

import hypothesis
import schemathesis
from hypothesis import HealthCheck, Phase

from service.testing.fuzz import fuzz_app, load_schema, running, validate


def campaign(examples: int, max_seconds: float, seed: int) -> dict[str, Any]:
    """Fuzz every operation with up to ``examples`` cases each; counts by status and the failures."""
    statuses: collections.Counter[int] = collections.Counter()
    failures: list[str] = []
    deviations: collections.Counter[str] = collections.Counter()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        app = fuzz_app(Path(tmp))
        schema = load_schema(app)
        with running():
            for result in schema.get_all_operations():
                operation = result.ok()
                left = max_seconds - (time.monotonic() - t0)
                if left <= 0:
                    break

                @hypothesis.given(case=operation.as_strategy())
                @hypothesis.settings(max_examples=examples, deadline=None, database=None, derandomize=False,
                                     phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
                @hypothesis.seed(seed)
                def check(case: Any) -> None:
                    if time.monotonic() - t0 > max_seconds:
                        return
                    try:
                        response, known = validate(case)
                    except (Exception, BaseExceptionGroup) as exc:  # a failed check: record it, keep fuzzing
                        failures.append(f"{case.operation.label}: {type(exc).__name__}: {str(exc)[:300]}")
                        statuses[0] += 1
                        return
                    deviations.update(known)
                    if response is not None:
                        statuses[response.status_code] += 1

                check()
    return {"cases": sum(statuses.values()) + sum(deviations.values()), "statuses": dict(sorted(statuses.items())),
            "server_errors": sum(n for s, n in statuses.items() if s >= 500), "failures": failures,
            "deviations": dict(deviations), "seconds": time.monotonic() - t0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=200, help="cases per operation (default 200)")
    parser.add_argument("--max-seconds", type=float, default=600.0, help="stop after this long (default 600)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    out = campaign(args.examples, args.max_seconds, args.seed)
    print(f"# fuzz: schemathesis {schemathesis.__version__ if hasattr(schemathesis, '__version__') else ''} "
          f"examples/operation={args.examples} seed={args.seed}")
    print(f"cases {out['cases']}  statuses {out['statuses']}  5xx {out['server_errors']}  "
          f"failed checks {len(out['failures'])}  time {out['seconds']:.0f} s")
    for what, n in out["deviations"].items():
        print(f"  known deviation x{n}: {what}")
    for line in out["failures"][:20]:
        print("  " + line)
    return 1 if out["failures"] or out["server_errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
