"""The daemon's times (``time.monotonic_ns()``, CLOCK_MONOTONIC) on liblsl's clock (``pylsl.local_clock()``, s).

On Linux liblsl's clock is ``std::chrono::steady_clock``, which is CLOCK_MONOTONIC too, so the offset measured
here is 0 to within the reads' own duration; it is measured anyway (once, at start), so that the mapping holds on
a liblsl whose clock has another origin. Both clocks run at the same rate (they are the same oscillator), so one
offset serves the whole run: a sample's LSL time is its trigger time plus :func:`offset_s`.
"""

from __future__ import annotations

import time

import pylsl

READS = 15
"""The offset is the one of the read pair (monotonic, local_clock, monotonic) with the shortest span of these."""


def offset_s() -> float:
    """``local_clock() - monotonic`` (s), from the tightest of :data:`READS` bracketed reads."""
    best = None
    for _ in range(READS):
        before = time.monotonic_ns()
        lsl = pylsl.local_clock()
        after = time.monotonic_ns()
        if best is None or after - before < best[0]:
            best = (after - before, lsl - (before + after) / 2e9)
    return best[1]


def lsl_time_s(t_ns: int, offset: float) -> float:
    """The LSL time (s) of the daemon's time ``t_ns`` (ns)."""
    return t_ns / 1e9 + offset
