"""An in-process trigger line: pulses fanned out to the simulated cameras wired to it.

The trigger board emulator (or a test) calls :meth:`PulseLine.fire` for pulse k at board time ``t_board_us`` (and
the host time of its edge, which the emulator knows from its clock); every
camera in external-trigger mode that is open and wired to the line receives it on its own queue, as cameras on one
trigger cable all see the same edge.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time


@dataclasses.dataclass(frozen=True)
class Pulse:
    index: int
    """The board's pulse counter k."""
    t_board_us: int
    """The board's time of the pulse's rising edge, µs since it started."""
    t_host_ns: int
    """The host's time (``time.monotonic_ns``) of that edge."""


RUN_GAP_US = 100_000
"""Pulses this far apart (µs) or more belong to two runs (or a run and its pause)."""


class Tap:
    """The pulses one camera receives, oldest first. With ``buffers`` (a camera's frame buffers), a pulse that
    comes while that many are already waiting for the consumer pushes the oldest waiting one out: that frame is
    *lost* (the camera exposed, its counter advanced, but the frame is not delivered), as with a driver that keeps
    the newest frames, so that a consumer that fell behind catches up instead of staying behind. The first pulse
    of a run (the first, or one after a pause of :data:`RUN_GAP_US`) is never pushed out: the frame-set assembler
    anchors a camera on it. ``buffers=0``: nothing is ever lost."""

    def __init__(self, buffers: int = 0):
        self.buffers = buffers
        self._pending: collections.deque[tuple[Pulse, bool]] = collections.deque()
        self._kept = 0
        self._last_us: int | None = None
        self._protected = False
        self._ready = threading.Condition()

    def put(self, pulse: Pulse) -> None:
        with self._ready:
            starts_run = self._last_us is None or pulse.t_board_us - self._last_us >= RUN_GAP_US
            self._last_us = pulse.t_board_us
            if self.buffers and self._kept >= self.buffers:
                for i, (old, kept) in enumerate(self._pending):
                    if kept and not (i == 0 and self._protected):
                        self._pending[i] = (old, False)
                        self._kept -= 1
                        break
            if starts_run and not self._pending:
                self._protected = True
            self._pending.append((pulse, True))
            self._kept += 1
            self._ready.notify()

    def waiting(self) -> bool:
        """Whether a pulse is waiting for :meth:`get`."""
        return bool(self._pending)

    def get(self, *, timeout: float) -> tuple[Pulse, bool]:
        """The next pulse, and whether its frame was kept; queue.Empty when none comes within ``timeout`` s."""
        with self._ready:
            if not self._pending and not self._ready.wait(timeout):  # only put() notifies, once it has put
                raise queue.Empty
            pulse, kept = self._pending.popleft()
            self._kept -= kept
            self._protected = False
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

    def fire(self, index: int, t_board_us: int, t_host_ns: int | None = None) -> None:
        """Fire pulse ``index``, its edge at board time ``t_board_us`` and host time ``t_host_ns`` (default: now)."""
        pulse = Pulse(index, t_board_us, time.monotonic_ns() if t_host_ns is None else t_host_ns)
        with self._lock:
            taps = list(self._taps)
        for tap in taps:
            tap.put(pulse)
