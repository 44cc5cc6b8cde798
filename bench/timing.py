"""The benchmarks' clock: the median over several runs, because this machine is shared and noisy."""

import time
from collections.abc import Callable

import numpy as np


def median_s(fn: Callable[[], object], *, runs: int, calls: int) -> float:
    """Median over ``runs`` runs of the mean seconds per call of ``fn`` over ``calls`` calls."""
    return medians_s([fn], runs=runs, calls=calls)[0]


def medians_s(
    fns: list[Callable[[], object]], *, runs: int, calls: int, clock: Callable[[], float] = time.perf_counter
) -> list[float]:
    """:func:`median_s` of each of ``fns``, taking turns in each run, so that each is measured under the same load of
    a shared machine; ``clock`` is the time measured (``time.thread_time``: this thread's CPU)."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(runs):
        for fn, out in zip(fns, times):
            start = clock()
            for _ in range(calls):
                fn()
            out.append((clock() - start) / calls)
    return [float(np.median(t)) for t in times]
