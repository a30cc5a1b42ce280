"""Malformed requests that the tests and ``bench.reliability`` send: each must be a 422, never a 500."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .servers import with_value

__all__ = ["PATHS", "STRUCTURAL"]

PATHS: list[tuple[str | int, ...]] = [
    ("system", "A", 0, 1), ("system", "B", 1, 0), ("system", "disturbance", "mean", 0),
         ("system", "disturbance", "cov", 0, 0), ("input_set", "lower", 0), ("safe_set", "upper", 1),
         ("target_set", "lower", 0), ("x0", 1), ("horizon",)]
"""Where a bad number may go in the double integrator's request body."""


def _ragged(body: dict[str, Any]) -> dict[str, Any]:
    return with_value(body, ("system", "A", 1), [0.0, 1.0, 2.0])


STRUCTURAL: dict[str, Callable[[Any], Any]] = {
    "ragged A": _ragged,
    "A nested too deep": lambda b: with_value(b, ("system", "A"), [[[[1.0]]]]),
    "A flat": lambda b: with_value(b, ("system", "A"), [1.0, 0.1]),
    "x0 as a string": lambda b: with_value(b, ("x0",), "0.1, 0.9"),
    "x0 nested three deep": lambda b: with_value(b, ("x0",), [[[0.1, 0.9]]]),
    "empty x0": lambda b: with_value(b, ("x0",), []),
    "zero-dimensional A": lambda b: with_value(b, ("system", "A"), []),
    "A of empty rows": lambda b: with_value(b, ("system", "A"), [[]]),
    "B with no columns": lambda b: with_value(b, ("system", "B"), [[], []]),
    "asymmetric covariance": lambda b: with_value(b, ("system", "disturbance", "cov"), [[0.01, 0.005], [0.0, 0.01]]),
    "indefinite covariance": lambda b: with_value(b, ("system", "disturbance", "cov"), [[0.01, 0.1], [0.1, 0.01]]),
    "negative variance": lambda b: with_value(b, ("system", "disturbance", "cov"), [[-0.01, 0.0], [0.0, 0.01]]),
    "empty box": lambda b: with_value(b, ("target_set",), {"lower": [0.5, 0.5], "upper": [-0.5, 0.5]}),
    "empty polytope": lambda b: with_value(b, ("safe_set",), {"H": [[1.0, 0.0], [-1.0, 0.0]], "g": [-1.0, -1.0]}),
    "polytope without rows": lambda b: with_value(b, ("safe_set",), {"H": [], "g": []}),
    "horizon 0": lambda b: with_value(b, ("horizon",), 0),
    "negative horizon": lambda b: with_value(b, ("horizon",), -3),
    "huge horizon": lambda b: with_value(b, ("horizon",), 10**12),
    "fractional horizon": lambda b: with_value(b, ("horizon",), 2.5),
    "unknown method": lambda b: with_value(b, ("method",), "magic"),
    "unknown field": lambda b: with_value(b, ("surprise",), 1),
    "system missing": lambda b: {k: v for k, v in b.items() if k != "system"},
    "a list instead of an object": lambda b: [b],
    "confidence 1": lambda b: with_value(b, ("options",), {"confidence": 1.0}),
    "time limit huge": lambda b: with_value(b, ("options",), {"time_limit_s": 1e9}),
}
