"""An in-process trigger line: pulses fanned out to the simulated cameras wired to it.

The trigger board emulator (or a test) calls :meth:`PulseLine.fire` for pulse k at board time ``t_board_us``; every
camera in external-trigger mode that is open and wired to the line receives it on its own queue, as cameras on one
trigger cable all see the same edge.
"""

from __future__ import annotations

import dataclasses
import queue
import threading


@dataclasses.dataclass(frozen=True)
class Pulse:
    index: int
    """The board's pulse counter k."""
    t_board_us: int
    """The board's time of the pulse's rising edge, µs since it started."""


class PulseLine:
    def __init__(self) -> None:
        self._taps: list[queue.SimpleQueue[Pulse]] = []
        self._lock = threading.Lock()

    def tap(self) -> queue.SimpleQueue[Pulse]:
        """A new queue that receives every pulse fired from now on."""
        q: queue.SimpleQueue[Pulse] = queue.SimpleQueue()
        with self._lock:
            self._taps.append(q)
        return q

    def untap(self, q: queue.SimpleQueue[Pulse]) -> None:
        with self._lock:
            if q in self._taps:
                self._taps.remove(q)

    def fire(self, index: int, t_board_us: int) -> None:
        pulse = Pulse(index, t_board_us)
        with self._lock:
            taps = list(self._taps)
        for q in taps:
            q.put(pulse)
