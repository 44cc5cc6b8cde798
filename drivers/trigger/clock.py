"""Board time to host time: an offset and a drift, estimated from the lower envelope of arrival times.

Each heartbeat carries the board clock when it was written; the host notes when the line arrived on its
monotonic clock. Arrival = board time mapped to the host + a latency that is never negative and usually near its
minimum (the line's transmission and the USB poll) but sometimes much longer (a busy host). The noise is
one-sided, so least squares would be pulled up by every late line. Instead the mapping is the line that lies
under every sample of the window and is as close to them as possible -- the linear-programming estimator of clock
skew (Moon, Skelly and Towsley, 1999): minimising the sum of the gaps above the line, under the constraint that no
sample is below it, gives the edge of the samples' lower convex hull that spans their mean board time. Its slope is
the drift of the board's oscillator (a ceramic resonator on the Uno is good to about 0.5 %, a crystal to about
50 ppm), tracked over a sliding window so that a warming oscillator is followed. Until the samples span
``min_span_s`` the drift is taken as zero: over a short span the latency jitter (up to a millisecond) would make a
slope worse than none (a jitter of 1 ms over 50 ms is 2 %).

The mapped time is late by the minimum transport latency (a line at 115200 baud takes about 1.5 ms, USB adds up
to 1 ms), a constant for a connection. Hardware-synchronised frame assembly groups by pulse index and does not
depend on it.
"""

from __future__ import annotations

import threading
from collections import deque


def _cross(o: tuple[int, int], a: tuple[int, int], b: tuple[int, int]) -> int:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


class ClockMapper:
    """Maps board microseconds to host monotonic nanoseconds. Thread-safe.

    The estimate uses the samples of the last ``window_s`` seconds of board time, at most ``max_samples`` of
    them; the drift is estimated once they span ``min_span_s``."""

    def __init__(self, *, window_s: float = 60.0, max_samples: int = 1024, min_span_s: float = 2.0) -> None:
        if window_s <= 0 or max_samples < 2 or not 0 <= min_span_s < window_s:
            raise ValueError("need window_s > 0, max_samples >= 2 and 0 <= min_span_s < window_s")
        self._window_us = int(window_s * 1e6)
        self._min_span_us = int(min_span_s * 1e6)
        self._samples: deque[tuple[int, int]] = deque(maxlen=max_samples)  # (x µs, y ns) from the origin
        self._lock = threading.Lock()
        self._origin: tuple[int, int] | None = None  # (board µs, host ns) of the first sample
        self._intercept_ns = 0.0
        self._slope = 0.0  # host ns per board µs, beyond the nominal 1000
        self.samples = 0

    def reset(self) -> None:
        """Forget everything (the board was reset, or its clock stepped)."""
        with self._lock:
            self._samples.clear()
            self._origin = None
            self._intercept_ns = 0.0
            self._slope = 0.0
            self.samples = 0

    def observe(self, t_board_us: int, t_host_ns: int) -> None:
        """One sample: a line stamped ``t_board_us`` by the board arrived at ``t_host_ns`` (time.monotonic_ns).
        Samples come in board-time order."""
        with self._lock:
            if self._origin is None:
                self._origin = (t_board_us, t_host_ns)
            x = t_board_us - self._origin[0]
            y = t_host_ns - self._origin[1] - 1000 * x
            if self._samples and x <= self._samples[-1][0]:
                if x < self._samples[-1][0]:
                    raise ValueError(f"board time {t_board_us} µs is before the previous sample's")
                if y >= self._samples[-1][1]:
                    return
                self._samples.pop()
            self._samples.append((x, y))
            while self._samples[0][0] < x - self._window_us:
                self._samples.popleft()
            self.samples += 1
            self._fit()

    def _fit(self) -> None:
        hull: list[tuple[int, int]] = []
        for point in self._samples:
            while len(hull) >= 2 and _cross(hull[-2], hull[-1], point) <= 0:
                hull.pop()
            hull.append(point)
        if len(hull) == 1 or hull[-1][0] - hull[0][0] < self._min_span_us:
            self._slope, self._intercept_ns = 0.0, float(min(y for _, y in self._samples))
            return
        mean_x = sum(x for x, _ in self._samples) / len(self._samples)
        for (x0, y0), (x1, y1) in zip(hull, hull[1:]):
            if x1 >= mean_x:
                break
        self._slope = (y1 - y0) / (x1 - x0)
        self._intercept_ns = y0 - self._slope * x0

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
