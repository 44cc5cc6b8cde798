"""Board time to host time: an offset and a drift, estimated from the lower envelope of arrival times.

Each heartbeat carries the board clock when it was written; the host notes when the line arrived on its
monotonic clock. Arrival = board time mapped to the host + a latency that is never negative and usually near its
minimum (the line's transmission and the USB poll) but sometimes much longer (a busy host, a queue on the board).
So the estimator keeps, for each bucket of board time, the sample with the smallest host-minus-board difference,
and fits a straight line through those minima by least squares: its intercept is the offset, its slope the drift
of the board's oscillator (a ceramic resonator on the Uno is good to about 0.5 %, a crystal to about 50 ppm).

The mapped time is therefore late by the minimum transport latency (a line at 115200 baud takes about 1.5 ms,
USB adds up to 1 ms), a constant for a connection. Hardware-synchronised frame assembly groups by pulse index and
does not depend on it.
"""

from __future__ import annotations

import threading
from collections import deque


class ClockMapper:
    """Maps board microseconds to host monotonic nanoseconds. Thread-safe.

    ``bucket_s`` is the length of board time over which one minimum is taken; ``buckets`` how many of the latest
    minima the fit uses (so the drift estimate follows a slowly changing oscillator)."""

    def __init__(self, *, bucket_s: float = 1.0, buckets: int = 30) -> None:
        if bucket_s <= 0 or buckets < 2:
            raise ValueError("bucket_s must be > 0 and buckets >= 2")
        self._bucket_us = int(bucket_s * 1e6)
        self._minima: deque[tuple[int, int]] = deque(maxlen=buckets)  # (x_us, y_ns) per bucket
        self._lock = threading.Lock()
        self._origin: tuple[int, int] | None = None  # (board µs, host ns) of the first sample
        self._bucket = -1
        self._intercept_ns = 0.0
        self._slope = 0.0  # ns of host time per µs of board time, beyond the nominal 1000
        self.samples = 0

    def reset(self) -> None:
        """Forget everything (the board was reset, or its clock stepped)."""
        with self._lock:
            self._minima.clear()
            self._origin = None
            self._bucket = -1
            self._intercept_ns = 0.0
            self._slope = 0.0
            self.samples = 0

    def observe(self, t_board_us: int, t_host_ns: int) -> None:
        """One sample: a line stamped ``t_board_us`` by the board arrived at ``t_host_ns`` (time.monotonic_ns)."""
        with self._lock:
            if self._origin is None:
                self._origin = (t_board_us, t_host_ns)
            x = t_board_us - self._origin[0]
            y = t_host_ns - self._origin[1] - 1000 * x
            bucket = x // self._bucket_us
            if bucket == self._bucket:
                if y < self._minima[-1][1]:
                    self._minima[-1] = (x, y)
            else:
                self._minima.append((x, y))
                self._bucket = bucket
            self.samples += 1
            self._fit()

    def _fit(self) -> None:
        n = len(self._minima)
        if n == 1:
            self._intercept_ns, self._slope = float(self._minima[0][1]), 0.0
            return
        mean_x = sum(x for x, _ in self._minima) / n
        mean_y = sum(y for _, y in self._minima) / n
        sxx = sum((x - mean_x) ** 2 for x, _ in self._minima)
        sxy = sum((x - mean_x) * (y - mean_y) for x, y in self._minima)
        self._slope = sxy / sxx if sxx > 0 else 0.0
        self._intercept_ns = mean_y - self._slope * mean_x

    @property
    def ready(self) -> bool:
        """True once a sample has been seen."""
        with self._lock:
            return self._origin is not None

    @property
    def drift_ppm(self) -> float:
        """How much faster the host clock runs than the board's, in parts per million."""
        with self._lock:
            return self._slope * 1e3

    @property
    def offset_ns(self) -> int:
        """Host time (ns) that board time 0 maps to."""
        return self.to_host_ns(0)

    def to_host_ns(self, t_board_us: int) -> int:
        """Host monotonic time (ns) of board time ``t_board_us``. Raises :class:`RuntimeError` before the first
        sample."""
        with self._lock:
            if self._origin is None:
                raise RuntimeError("no clock sample yet")
            x = t_board_us - self._origin[0]
            return self._origin[1] + 1000 * x + round(self._intercept_ns + self._slope * x)
