"""A camera node's clock, and the central daemon's estimate of it (docs/nodes.md, "Time").

A node stamps its frames with its own clock (:class:`NodeClock`: CLOCK_MONOTONIC of its host, which no other host
shares). The central daemon estimates how that clock stands to its own from NTP-style exchanges over the link
(:class:`ClockEstimator`): it sends a ping at t1 (its clock), the node receives it at t2 and answers at t3 (the
node's clock), the answer arrives at t4 (its clock). Each exchange gives an offset, node − central,
θ = ((t2 − t1) + (t3 − t4)) / 2, at central time (t1 + t4) / 2, true to within half its round trip
δ = (t4 − t1) − (t3 − t2) however the delay splits between the two ways. The estimate is a straight line through the
exchange of least round trip in each of the last :data:`CHUNKS` chunks of :data:`CHUNK` exchanges (a queue on the
way or a preempted thread only ever lengthens a round trip, so the shortest is the truest): its offset and drift,
and an uncertainty of the half round trip of the worst exchange it went through, plus the line's residual.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque

import numpy as np

CHUNK = 8
"""Exchanges per chunk: the line goes through the one of least round trip of each."""
CHUNKS = 8
"""Chunks in the window: the line is fitted to the last ``CHUNKS`` chunks' best exchanges."""


class NodeClock:
    """A node's clock, ns: this host's CLOCK_MONOTONIC, or (to stand for another host's, in tests) that clock
    ``offset_ns`` ahead and running ``drift_ppm`` fast from the moment it is made."""

    def __init__(self, *, offset_ns: int = 0, drift_ppm: float = 0.0):
        self.offset_ns, self.drift_ppm = offset_ns, drift_ppm
        self._origin_ns = time.monotonic_ns()

    def of(self, t_monotonic_ns: int) -> int:
        """This clock's reading when CLOCK_MONOTONIC read ``t_monotonic_ns``."""
        if not (self.offset_ns or self.drift_ppm):
            return t_monotonic_ns
        return t_monotonic_ns + self.offset_ns + round((t_monotonic_ns - self._origin_ns) * self.drift_ppm * 1e-6)

    def now(self) -> int:
        return self.of(time.monotonic_ns())


@dataclasses.dataclass(frozen=True)
class ClockEstimate:
    """A node's clock, node − central: ``offset_ns`` at central time ``t_ref_ns``, changing by ``drift`` ns per ns
    of central time (1e-6: 1 ppm), to within ``uncertainty_ns``; from ``exchanges`` exchanges."""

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
    """The line through ``best`` (round trip, central time, offset) by least squares; with one point, or points
    too close in time for a drift, the offset of the one of least round trip and no drift."""
    trips, times, offsets = (np.array(v) for v in zip(*best))
    bound = trips.max() / 2
    t_ref = int(times[-1])
    span = times.max() - times.min()
    if len(best) < 3 or span < 1e8:  # under 0.1 s: no drift to tell
        k = int(np.argmin(trips))
        return ClockEstimate(float(offsets[k]), 0.0, int(times[k]), float(trips[k] / 2), exchanges)
    x = times - t_ref
    drift, offset = np.polyfit(x, offsets, 1)
    residual = offsets - (offset + drift * x)
    return ClockEstimate(float(offset), float(drift), t_ref, float(bound + math.sqrt(np.mean(residual**2))), exchanges)
