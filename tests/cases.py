"""Shared problem builders for the tests: the reference systems of :mod:`worker.engine.reference`."""

from __future__ import annotations

from worker.engine.reference import X1, X2, chain, chain_problem, cwh, double_integrator

__all__ = ["X1", "X2", "chain", "chain_problem", "cwh", "double_integrator"]
