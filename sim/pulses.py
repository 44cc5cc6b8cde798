"""An in-process trigger line: pulses fanned out to the simulated cameras wired to it.

The trigger board emulator (or a test) calls :meth:`PulseLine.fire` for pulse k at board time ``t_board_us``; every
camera in external-trigger mode that is open and wired to the line receives it on its own queue, as cameras on one
trigger cable all see the same edge.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading


@dataclasses.dataclass(frozen=True)
class Pulse:
    index: int
    """The board's pulse counter k."""
    t_board_us: int
    """The board's time of the pulse's rising edge, µs since it started."""


class Tap:
    """The pulses one camera receives, oldest first. With ``buffers`` (a camera's frame buffers), a pulse that
    comes while that many earlier ones are still waiting for the consumer is *lost*: the camera exposes (its counter
    advances) but has no buffer to put the frame in, so the newest frames go, as on a real camera; the first frames
    of a run are always kept. ``buffers=0``: nothing is ever lost."""

    def __init__(self, buffers: int = 0):
        self.buffers = buffers
        self._pending: collections.deque[tuple[Pulse, bool]] = collections.deque()
        self._kept = 0
        self._ready = threading.Condition()

    def put(self, pulse: Pulse) -> None:
        with self._ready:
            kept = not self.buffers or self._kept < self.buffers
            self._pending.append((pulse, kept))
            self._kept += kept
            self._ready.notify()

    def get(self, *, timeout: float) -> tuple[Pulse, bool]:
        """The next pulse, and whether its frame was kept; queue.Empty when none comes within ``timeout`` s."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._pending, timeout):
                raise queue.Empty
            pulse, kept = self._pending.popleft()
            self._kept -= kept
            return pulse, kept


class PulseLine:
    def __init__(self) -> None:
        self._taps: list[Tap] = []
        self._lock = threading.Lock()

    def tap(self, buffers: int = 0) -> Tap:
        """A new :class:`Tap` that receives every pulse fired from now on."""
        tap = Tap(buffers)
        with self._lock:
            self._taps.append(tap)
        return tap

    def untap(self, tap: Tap) -> None:
        with self._lock:
            if tap in self._taps:
                self._taps.remove(tap)

    def fire(self, index: int, t_board_us: int) -> None:
        pulse = Pulse(index, t_board_us)
        with self._lock:
            taps = list(self._taps)
        for tap in taps:
            tap.put(pulse)
