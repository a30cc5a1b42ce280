"""Scrambled Sobol points (Matousek's linear matrix scramble plus a digital shift), compiled.

scipy's ``qmc.Sobol(scramble=True)`` scrambles all 30 direction numbers of every
coordinate in a cubic loop: 37 ms per randomization at 400 dimensions, most of
the first query of a 40-state system (8 randomizations per point set, several
sets).  The scramble is linear over GF(2), so scrambling only the m direction
numbers that 2^m points use, then generating the points by the Gray-code
recursion (point i is point i - 1 XOR the direction number of the lowest set
bit of i, which is how scipy orders its points too), gives the same kind of
point set in a fraction of a millisecond.  The direction numbers themselves are
scipy's (Joe and Kuo's), read off unscrambled points: in Gray-code order the
point at index 2^(j+1) - 1 is direction number j.

Each point is uniform on the 2^-30 grid of the cube (the digital shift), every
set of 2^m points is still a (t, m, s)-net (a nonsingular lower-triangular
scramble keeps each elementary interval's count), and randomizations drawn from
independent seeds are independent: what an RQMC estimate and its standard error
need.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from scipy.stats import qmc

__all__ = ["BITS", "Sobol", "scrambled_sobol"]

BITS = 30          # binary digits per coordinate, as scipy's default


@functools.lru_cache(maxsize=16)
def _directions(d: int, m: int) -> np.ndarray:
    """The first ``m`` direction numbers of each of ``d`` coordinates as ``BITS``-bit integers, shape (d, m)."""
    engine = qmc.Sobol(d, scramble=False, bits=BITS)
    V = np.empty((d, m), dtype=np.uint32)
    for j in range(m):
        engine.reset()
        engine.fast_forward((1 << (j + 1)) - 1)
        V[:, j] = (engine.random(1)[0] * 2.0 ** BITS).astype(np.uint32)
    return V


@numba.njit(cache=True)
def _parity(v: np.uint32) -> int:
    v ^= v >> 16
    v ^= v >> 8
    v ^= v >> 4
    v ^= v >> 2
    v ^= v >> 1
    return int(v & 1)


@numba.njit(cache=True)
def _scramble(V: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The scrambled direction numbers, shape (m, d): digit rows ``rows`` (d, BITS) applied to ``V`` (d, m)."""
    d, m = V.shape
    W = np.empty((m, d), dtype=np.uint32)
    for k in range(d):
        for j in range(m):
            y = 0
            for i in range(BITS):
                y |= _parity(rows[k, i] & V[k, j]) << (BITS - 1 - i)
            W[j, k] = y
    return W


@numba.njit(cache=True)
def _fill(W: np.ndarray, x: np.ndarray, start: int, out: np.ndarray) -> None:
    """``out[i]`` = point ``start + i``; ``x`` holds point ``start - 1`` (the shift when ``start`` is 0) and is
    left holding the last point filled."""
    d = W.shape[1]
    scale = 2.0 ** -BITS
    for i in range(out.shape[0]):
        index = start + i
        if index > 0:
            low = 0
            while not (index >> low) & 1:
                low += 1
            for k in range(d):
                x[k] ^= W[low, k]
        for k in range(d):
            out[i, k] = x[k] * scale


class Sobol:
    """One scrambled Sobol set of ``size`` points in ``d`` dimensions, drawn in order piece by piece:
    :meth:`fill` continues where the last piece ended (the same points as :func:`scrambled_sobol`)."""

    def __init__(self, d: int, size: int, rng: np.random.Generator) -> None:
        m = max(int(np.ceil(np.log2(max(size, 1)))), 0)
        digit = (1 << (BITS - 1 - np.arange(BITS, dtype=np.int64))).astype(np.uint32)    # digit i's bit
        above = (~((digit.astype(np.int64) << 1) - 1) & ((1 << BITS) - 1)).astype(np.uint32)   # digits before i
        rows = (rng.integers(0, 1 << BITS, size=(d, BITS), dtype=np.uint32) & above) | digit
        self._x = np.asarray(rng.integers(0, 1 << BITS, size=d, dtype=np.uint32))     # the digital shift
        self._W = _scramble(_directions(d, m), rows)
        self._next = 0

    def fill(self, out: np.ndarray) -> None:
        """The next ``len(out)`` points into ``out`` (shape (count, d))."""
        _fill(self._W, self._x, self._next, out)
        self._next += out.shape[0]


def scrambled_sobol(out: np.ndarray, rng: np.random.Generator) -> None:
    """Fill ``out`` (M x d) with the first M points of a Sobol set scrambled by ``rng``.

    Digit i of a coordinate (i = 0 the most significant) becomes digit i XOR the digits before it
    that a random lower-triangular matrix with a unit diagonal picks; then a random digital shift.
    """
    Sobol(out.shape[1], out.shape[0], rng).fill(out)
