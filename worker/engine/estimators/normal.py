"""The standard normal's lower tail and quantile in straight-line arithmetic, for loops that vectorize.

scipy's ``ndtr``/``ndtri`` (and libm's ``erfc``, ``exp``, ``log``) are opaque calls: a loop that makes
them runs one sample at a time, and the Genz weights of a certificate spend most of their time there.
These versions are polynomials, a few comparisons and bit manipulations of the exponent, so numba
(LLVM) turns a loop over samples into AVX2 code, four samples per instruction:

- :func:`exp_neg`: exp(v + low) for v + low <= 0 (Cody-Waite reduction, degree-13 Taylor polynomial, the
  exponent set by its bits; 0 below -708, where the result is under 1e-307 anyway);
- :func:`log_pos`: ln x for normal positive x (the mantissa in [sqrt(1/2), sqrt(2)), atanh series);
- :func:`lower_tail`: Phi(-y) for y >= 0 (inf included), as ``t exp(-y^2/2 + g(2t - 1))``,
  ``t = c / (c + y)``, y^2 / 2 split into an exact head and a small rest;
- :func:`lower_quantile`: Phi^{-1}(q) for q in (0, 1/2], as ``r h(x)``, ``r = sqrt(-2 ln q)``, x affine
  in ln r (q below 1e-300 is taken as 1e-300: a mass that small makes its weight 0 in effect).

``g`` and ``h`` are degree-28 polynomials fitted in 50-digit arithmetic (:mod:`.normal_fit`, tables
in :mod:`.normal_tables`).  Every polynomial is evaluated as four interleaved Horner chains in x^4
(:func:`_poly`): the loops are bound by the latency of dependent multiply-adds, not by their number,
so four chains of a quarter of the length take about a quarter of the time; likewise
:func:`lower_quantile` takes ln r as ln(r^2) / 2, so that the square root and the second logarithm
run side by side (measured on the double integrator's truncated intervals: 118-128 against 162-167 ns
per interval).  Measured against mpmath (tests/test_normal.py): relative error of
:func:`lower_tail` within 4 eps (relative), :func:`lower_quantile` within 4 eps of max(1, |z|).
Every function here must be called from code compiled with ``error_model="numpy"`` (no
zero-division branch, which would keep a loop from vectorizing) and without ``reassoc``
(fast-math reassociation would undo the reductions).  numba's cache of a compiled caller does not
see edits here: after changing this module, delete the callers' cache files
(``worker/engine/estimators/__pycache__/dense.*.nb[ic]``).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic

from .normal_fit import log_r_range
from .normal_tables import CDF_TAIL, QUANTILE

__all__ = ["VECTOR_MATH", "exp_neg", "log_pos", "lower_quantile", "lower_tail", "truncated_block"]

VECTOR_MATH = {"contract", "nsz"}
"""The fast-math flags of these functions and of the loops that call them: fused multiply-adds, no
reassociation (see the module's docstring); those loops also take ``error_model="numpy"``."""


def _bitcast(source: Any, target: Any, llvm_type: ir.Type) -> Any:
    """A numba intrinsic reinterpreting the bits of a ``source`` value as a ``target`` one."""
    def typing(typingctx: Any, x: Any) -> Any:
        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.bitcast(args[0], llvm_type)
        return target(source), codegen
    return intrinsic(typing)


_bits: Any = _bitcast(types.float64, types.int64, ir.IntType(64))
"""The IEEE bits of a float64 as an int64 (a bitcast, no conversion)."""
_float: Any = _bitcast(types.int64, types.float64, ir.DoubleType())
"""The float64 whose IEEE bits are the int64 given."""


_LOG2E = 1.0 / math.log(2.0)
_LN2_HI = float.fromhex("0x1.62e42fee00000p-1")      # ln 2 in two parts: k * _LN2_HI is exact for |k| < 2^11
_LN2_LO = float.fromhex("0x1.a39ef35793c76p-33")
_ROUND = 6755399441055744.0                           # 1.5 * 2^52: adding it rounds to an integer
_ROUND_BITS = int(np.array(_ROUND).view(np.int64))
_EXP_TAYLOR = np.array([1.0 / math.factorial(j) for j in range(14)])
_EXP_FLOOR = -708.0                                   # exp(-708) ~ 3e-308, still a normal number


Quarters = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _quarters(c: np.ndarray) -> Quarters:
    """A polynomial's coefficients c_0, c_1, ... as the four lists c_{4i+j}, j = 0..3 (for :func:`_poly`)."""
    return (c[0::4].copy(), c[1::4].copy(), c[2::4].copy(), c[3::4].copy())


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def _horner(c: np.ndarray, y: float) -> float:
    p = c[c.size - 1]
    for j in range(c.size - 2, -1, -1):
        p = p * y + c[j]
    return p


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def _poly(c: Quarters, x: float) -> float:
    """sum_i c_i x^i from its coefficients in quarters (:func:`_quarters`): four Horner chains in x^4."""
    x2 = x * x
    x4 = x2 * x2
    return (_horner(c[0], x4) + x * _horner(c[1], x4)) + x2 * (_horner(c[2], x4) + x * _horner(c[3], x4))


_EXP = _quarters(_EXP_TAYLOR)


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def exp_neg(v: float, low: float = 0.0) -> float:
    """exp(v + low) for v + low <= 0, ``low`` a small correction kept out of the rounding of the sum."""
    vc = max(v + low, _EXP_FLOOR)
    shifted = vc * _LOG2E + _ROUND
    k = shifted - _ROUND                              # round((v + low) / ln 2), exactly
    r = ((v - k * _LN2_HI) + low) - k * _LN2_LO       # |r| <= ln(2) / 2; v - k * _LN2_HI is exact
    p = _poly(_EXP, r)
    scale = _float((_bits(shifted) - _ROUND_BITS + 1023) << 52)   # 2^k from its exponent bits
    return p * scale if v + low >= _EXP_FLOOR else 0.0


_MANTISSA = (1 << 52) - 1
_ONE_BITS = 1023 << 52
_TWO52_BITS = 0x4330000000000000                      # the bits of 2^52: OR-ing in an integer < 2^52 adds it
_SQRT_HALF = math.sqrt(0.5)
_ATANH = _quarters(np.array([2.0 / (2 * k + 1) for k in range(1, 12)]))   # ln m = 2 s + sum_k>=1 2 s^(2k+1) / (2k+1)


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def log_pos(x: float) -> float:
    b = _bits(x)
    e = _float((b >> 52) | _TWO52_BITS) - (4503599627370496.0 + 1023.0)   # the unbiased exponent, as a float
    m = _float((b & _MANTISSA) | _ONE_BITS)          # in [1, 2)
    big = m > 2.0 * _SQRT_HALF
    m = 0.5 * m if big else m
    e = e + 1.0 if big else e
    s = (m - 1.0) / (m + 1.0)
    s2 = s * s
    p = _poly(_ATANH, s2)       # s = (m - 1) / (m + 1)
    return e * _LN2_HI + (2.0 * s + (s * s2 * p + e * _LN2_LO))


_C = 2.0 * math.sqrt(2.0)
_CDF = _quarters(CDF_TAIL)
_Q = _quarters(QUANTILE)
_S0, _S1 = log_r_range()
_QMIN = 1e-300


_TAIL_END = 40.0       # Phi(-40) ~ 4e-350: 0 in double precision


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def lower_tail(y: float) -> float:
    yc = min(y, _TAIL_END)
    t = _C / (_C + yc)
    head = float(np.float32(yc))          # 24 bits: head^2 / 2 is exact, so exp's argument loses nothing
    rest = yc - head
    return t * exp_neg(-0.5 * head * head,
                       _poly(_CDF, 2.0 * t - 1.0) - rest * (head + 0.5 * rest))


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def lower_quantile(q: float) -> float:
    w = -2.0 * log_pos(max(q, _QMIN))         # r^2
    x = (log_pos(w) - (_S0 + _S1)) / (_S1 - _S0)
    return math.sqrt(w) * _poly(_Q, x)


@numba.njit(inline="always", fastmath=VECTOR_MATH, error_model="numpy")
def truncated_block(work: np.ndarray, count: int, draw: bool) -> None:
    """Masses and inverse-CDF draws of ``count`` standard normals truncated to intervals, in place.

    On entry rows 0, 1, 2 of ``work`` (shape (6, >= count)) hold the interval ends a, b and the
    uniform coordinates u; on return row 3 holds ``P(a < Z < b)`` and, with ``draw``, row 2 the draw
    in [a, b] (rows 4 and 5 are scratch).  An interval with both ends positive is mirrored into the
    lower tail, so that every CDF value is a lower tail, where it keeps its relative precision (a
    mass of two deep tails too); a draw takes the quantile of the half it falls in, ``Phi(z)`` when
    that is at most 1/2, else ``1 - Phi(z)`` from the upper end's own tail (not a difference from
    1).  Short loops, one function each: one loop doing it all spills registers (0.64 against
    0.53 us a sample on the double integrator's final set).
    """
    a, b, u, mass, lo, hi = work[0], work[1], work[2], work[3], work[4], work[5]
    for t in range(count):
        up = a[t] > 0.0
        lo[t] = -b[t] if up else a[t]     # lo <= 0 from here on
        hi[t] = -a[t] if up else b[t]
        u[t] = 1.0 - u[t] if up else u[t]
    for t in range(count):
        lo[t] = lower_tail(-lo[t])        # Phi(lo)
    for t in range(count):
        h = hi[t]
        tail = lower_tail(abs(h))         # Phi(-|hi|)
        mass[t] = (tail if h <= 0.0 else 1.0 - tail) - lo[t]
        below = lo[t] + u[t] * mass[t]    # Phi(z) of the draw
        lower = below <= 0.5
        u[t] = below if lower else (tail if h > 0.0 else 1.0 - tail) + (1.0 - u[t]) * mass[t]
        hi[t] = 1.0 if lower else -1.0
    if draw:
        for t in range(count):
            z = lower_quantile(u[t]) * hi[t]
            z = -z if a[t] > 0.0 else z
            u[t] = min(max(z, a[t]), b[t])
