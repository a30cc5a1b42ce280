"""Small dense linear programs solved by HiGHS directly (``highspy``), for the per-query hot path.

scipy's ``linprog(method="highs")`` runs the same solver behind 1.5 ms of argument checking and
option translation a call; the max-margin start of an FTBU query (an 11-variable LP with about 40
rows on the double integrator) took 2.0 ms through it and 0.6 ms here (measured in one process).
The LPs solved once per problem (interior points, emptiness checks) keep ``linprog``.
"""

from __future__ import annotations

import highspy
import numpy as np

__all__ = ["maximize_linear"]


def maximize_linear(c: np.ndarray, A: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                    time_limit_s: float) -> np.ndarray | None:
    """argmax c.x subject to A x <= b and lower <= x <= upper (infinite entries: no bound), or None when
    HiGHS finds no optimum (infeasible, unbounded, or out of time after ``time_limit_s`` seconds)."""
    rows, cols = A.shape
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("time_limit", float(time_limit_s))
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = cols, rows
    lp.col_cost_ = -np.asarray(c, dtype=float)          # HiGHS minimizes
    lp.col_lower_ = np.where(np.isfinite(lower), lower, -highspy.kHighsInf).astype(float)
    lp.col_upper_ = np.where(np.isfinite(upper), upper, highspy.kHighsInf).astype(float)
    lp.row_lower_ = np.full(rows, -highspy.kHighsInf)
    lp.row_upper_ = np.asarray(b, dtype=float)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kRowwise
    lp.a_matrix_.start_ = np.arange(0, rows * cols + 1, cols, dtype=np.int32)
    lp.a_matrix_.index_ = np.tile(np.arange(cols, dtype=np.int32), rows)
    lp.a_matrix_.value_ = np.ascontiguousarray(A, dtype=float).ravel()
    h.passModel(lp)
    h.run()
    if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
        return None
    return np.array(h.getSolution().col_value, dtype=float)
