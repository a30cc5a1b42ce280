"""How fast this machine is right now: a fixed CPU workload, timed, printed beside a benchmark's figures.

The machines these benchmarks run on are shared: the same command's times moved by 1.5x within
minutes, and the load average does not show it (a neighbour's load is outside this machine's view).
``calibration_ms()`` times a fixed pure-Python loop and a fixed numpy product on one core: figures
taken while it reads 1.5x its lowest value come from a machine about 1.5x slower.
"""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["calibration_ms", "conditions"]


def _work() -> float:
    s = 0
    for i in range(1_000_000):
        s += i * i % 7
    a = np.arange(250_000, dtype=float).reshape(500, 500) / 250_000
    return float(s) + float((a @ a).sum())


def calibration_ms(repeats: int = 5) -> float:
    """The median milliseconds of the fixed workload (78 ms at best on the 2-core EPYC of docs/benchmarks.md)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _work()
        times.append(time.perf_counter() - t0)
    return 1000 * sorted(times)[len(times) // 2]


def conditions() -> str:
    """``[load average L, calibration C ms]`` for a benchmark's heading."""
    return f"  [load average {os.getloadavg()[0]:.1f}, calibration {calibration_ms():.0f} ms]"
