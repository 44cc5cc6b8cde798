"""The benchmarks' clock: the median over several runs, because this machine is shared and noisy."""

import time
from collections.abc import Callable

import numpy as np


def median_s(fn: Callable[[], object], *, runs: int, calls: int) -> float:
    """Median over ``runs`` runs of the mean seconds per call of ``fn`` over ``calls`` calls."""
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
    return float(np.median(times))
