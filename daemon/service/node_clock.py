"""A camera node's clock, and the central daemon's estimate of it (docs/nodes.md, "Time").

A node stamps its frames with its own clock (:class:`NodeClock`: CLOCK_MONOTONIC of its host, which no other host
shares). The central daemon estimates how that clock stands to its own from NTP-style exchanges over the link
(:class:`ClockEstimator`): it sends a ping at t1 (its clock), the node receives it at t2 and answers at t3 (the
node's clock), the answer arrives at t4 (its clock). Each exchange gives an offset, node − central,
θ = ((t2 − t1) + (t3 − t4)) / 2, at central time (t1 + t4) / 2, true to within half its round trip
δ = (t4 − t1) − (t3 − t2) however the delay splits between the two ways. A queue on the way or a thread that
wakes late only ever lengthens a round trip, so the shortest are the truest: the estimate is a straight line
(offset and drift) through the exchange of least round trip of each of the last :data:`CHUNKS` chunks of
:data:`CHUNK` exchanges, fitted by least squares weighted by 1/δ². The estimate at the latest of them is a
weighted sum Σ hᵢ θᵢ of their offsets, so that its error is at most Σ |hᵢ| δᵢ / 2 while the drift is constant over
the window: that is its stated uncertainty.
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque

import numpy as np

CHUNK = 8
"""Exchanges per chunk: the line goes through the one of least round trip of each."""
CHUNKS = 32
"""Chunks in the window: the line is fitted to the last ``CHUNKS`` chunks' best exchanges (at 20 exchanges a
second, 12.8 s: a drift error of 10 ppm moves the offset 0.1 ms in 10 s)."""
MIN_SPAN_NS = 10**9
"""The exchanges of a drift lie this far apart at least (before, the offset alone is estimated)."""


class NodeClock:
    """A node's clock, ns: this host's CLOCK_MONOTONIC, or (to stand for another host's, in tests) that clock
    ``offset_ns`` ahead and running ``drift_ppm`` fast from the moment it is made."""

    def __init__(self, *, offset_ns: int = 0, drift_ppm: float = 0.0):
        self.offset_ns, self.drift_ppm = offset_ns, drift_ppm
        self.origin_ns = time.monotonic_ns()
        """CLOCK_MONOTONIC when it was made (ns): the clock is ``offset_ns`` ahead then."""

    def of(self, t_monotonic_ns: int) -> int:
        """This clock's reading when CLOCK_MONOTONIC read ``t_monotonic_ns``."""
        if not (self.offset_ns or self.drift_ppm):
            return t_monotonic_ns
        return t_monotonic_ns + self.offset_ns + round((t_monotonic_ns - self.origin_ns) * self.drift_ppm * 1e-6)

    def now(self) -> int:
        return self.of(time.monotonic_ns())


@dataclasses.dataclass(frozen=True)
class ClockEstimate:
    """A node's clock, node − central: ``offset_ns`` at central time ``t_ref_ns`` to within ``uncertainty_ns``,
    changing by ``drift`` ns per ns of central time (1e-6: 1 ppm); from ``exchanges`` exchanges."""

    offset_ns: float
    drift: float
    t_ref_ns: int
    uncertainty_ns: float
    exchanges: int

    def offset_at(self, t_central_ns: int) -> float:
        """The offset (ns) at central time ``t_central_ns``."""
        return self.offset_ns + self.drift * (t_central_ns - self.t_ref_ns)

    def to_central(self, t_node_ns: int) -> int:
        """The central daemon's time (ns) when the node's clock read ``t_node_ns``."""
        return self.t_ref_ns + round((t_node_ns - self.t_ref_ns - self.offset_ns) / (1.0 + self.drift))


class ClockEstimator:
    """The estimate of one node's clock from its exchanges (:meth:`add`), kept over the last ``CHUNK × CHUNKS``."""

    def __init__(self) -> None:
        self._chunk: list[tuple[float, float, float]] = []
        """The exchanges of the chunk under way: (round trip, central time, offset), ns."""
        self._best: deque[tuple[float, float, float]] = deque(maxlen=CHUNKS)
        self.exchanges = 0
        self.estimate: ClockEstimate | None = None
        """The latest estimate (None before the first exchange)."""

    def add(self, t1: int, t2: int, t3: int, t4: int) -> ClockEstimate | None:
        """An exchange (ns): the ping sent at ``t1`` and the answer received at ``t4`` (central clock), the ping
        received at ``t2`` and answered at ``t3`` (node clock). Returns the new estimate; an exchange whose round
        trip is negative (the node's answer is not one to this ping's times) is ignored."""
        trip = (t4 - t1) - (t3 - t2)
        if trip < 0 or t3 < t2:
            return self.estimate
        self.exchanges += 1
        sample = (float(trip), (t1 + t4) / 2, ((t2 - t1) + (t3 - t4)) / 2)
        self._chunk.append(sample)
        best = [*self._best, min(self._chunk)]
        if len(self._chunk) == CHUNK:
            self._best.append(min(self._chunk))
            self._chunk = []
        self.estimate = _fit(best, self.exchanges)
        return self.estimate


def _fit(best: list[tuple[float, float, float]], exchanges: int) -> ClockEstimate:
    """The line through ``best`` (round trip, central time, offset), weighted by 1/round trip², at the latest time;
    with points too close in time for a drift, the weighted mean offset at the weighted mean time, and no drift.
    Its uncertainty: Σ |hᵢ| δᵢ/2 of the weights hᵢ that the estimate gives each offset."""
    trips, times, offsets = (np.array(v) for v in zip(*best))
    t_ref = int(times[-1])
    x = (times - t_ref) / 1e9  # s
    w = 1.0 / np.maximum(trips, 1.0) ** 2
    if times.max() - times.min() < MIN_SPAN_NS:  # at their weighted mean time, where a drift cancels out
        h = w / w.sum()
        return ClockEstimate(float(h @ offsets), 0.0, round(h @ times), float(h @ trips / 2), exchanges)
    X = np.stack([np.ones_like(x), x], axis=1)
    A = np.linalg.inv(X.T @ (w[:, None] * X))
    h = (A @ (X * w[:, None]).T)[0]  # the estimate at x = 0, as Σ hᵢ θᵢ
    drift = float((A @ (X * w[:, None]).T)[1] @ offsets) / 1e9
    return ClockEstimate(float(h @ offsets), drift, t_ref, float(np.abs(h) @ trips / 2), exchanges)
