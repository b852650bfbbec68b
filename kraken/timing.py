"""Timing helper of the benchmark scripts in tools/ (they import only the package)."""

from __future__ import annotations

import statistics
import time

__all__ = ["median_ms"]


def median_ms(fn, repeat: int, warmup: int = 1) -> float:
    """Median wall time of fn() in milliseconds over `repeat` calls, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3
