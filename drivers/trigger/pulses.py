"""What the trigger board hands to its consumers (the frame-set assembler, status sinks): :class:`Pulse` records,
delivered through a :class:`PulseStream` per subscriber, and the :class:`RunTracker` that turns the board's
reports into a gap-free sequence of pulses.

Because Timer1 makes the pulses in hardware, pulse ``k`` of a run happened at exactly ``t_first + k * period`` on
the board clock even when its report was lost (garbled, dropped on the board, or sent during a stall). The tracker
therefore fills every gap in the indices with pulses marked ``reported=False``: the cameras were triggered, only
the board's word for it is missing.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from mocapd.daemon.core.errors import DeviceTimeout


@dataclass(frozen=True, slots=True)
class Pulse:
    """One trigger pulse.

    - ``run``: 1 for the first run started through this driver, one more for each later START (a run restarted
      after a reconnect included); indices start again at 0 in each run.
    - ``index``: the pulse number k within the run, the key the frame-set assembler groups frames by.
    - ``t_board_us``: the pulse's rising edge on the board clock (µs since the board's reset).
    - ``t_host_ns``: the same instant on the host's ``time.monotonic_ns`` clock, from the board→host clock
      estimate (:class:`~mocapd.drivers.trigger.clock.ClockMapper`), late by the minimum transport latency.
    - ``exposed``: bit j set when enabled exposure input j saw an exposure start within one period after the
      edge; 0 when no input is enabled; None when the report was lost (nothing is known).
    - ``reported``: False when the board's report never arrived and the pulse was filled in from the period.
    """

    run: int
    index: int
    t_board_us: int
    t_host_ns: int
    exposed: int | None
    reported: bool


class PulseStream:
    """The pulses of one subscriber, oldest first. It never blocks the driver: when ``maxlen`` pulses are waiting,
    the oldest is dropped and counted in :attr:`dropped`."""

    def __init__(self, maxlen: int, on_close: Callable[[PulseStream], None]) -> None:
        if maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self._pulses: deque[Pulse] = deque()
        self._maxlen = maxlen
        self._ready = threading.Condition()
        self._on_close = on_close
        self.dropped = 0

    def put(self, pulse: Pulse) -> None:
        """Called by the driver's reader thread."""
        with self._ready:
            if len(self._pulses) == self._maxlen:
                self._pulses.popleft()
                self.dropped += 1
            self._pulses.append(pulse)
            self._ready.notify()

    def get(self, *, timeout_s: float) -> Pulse:
        """The oldest waiting pulse; raises :class:`DeviceTimeout` when none arrives within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._ready:
            while not self._pulses:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self._ready.wait(remaining):
                    if not self._pulses:
                        raise DeviceTimeout(f"no trigger pulse within {timeout_s} s")
            return self._pulses.popleft()

    def drain(self) -> list[Pulse]:
        """Every waiting pulse, without waiting."""
        with self._ready:
            pulses = list(self._pulses)
            self._pulses.clear()
            return pulses

    def close(self) -> None:
        """Unsubscribe."""
        self._on_close(self)

    def __enter__(self) -> PulseStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Report:
    """A pulse as the board reported it (one P line, or one pulse of a B line)."""

    index: int
    t_board_us: int
    exposed: int


class RunTracker:
    """Turns one run's reports into pulses, in index order with no gap. Not thread-safe (the reader thread owns
    it). ``to_host_ns`` maps board time to host time; ``period_us`` is the run's exact pulse period."""

    def __init__(self, run: int, period_us: int, to_host_ns: Callable[[int], int]) -> None:
        self.run = run
        self.period_us = period_us
        self._to_host_ns = to_host_ns
        self.next_index = 0
        self._t_first_us: int | None = None
        self.lost = 0  # pulses whose report never arrived (filled in, unless no report of the run arrived at all)
        self.t_stop_us: int | None = None  # board time at which a STOP took effect
        self.out_of_order = 0  # reports for an index already delivered

    def _pulse(self, index: int, t_board_us: int, exposed: int | None, reported: bool) -> Pulse:
        return Pulse(self.run, index, t_board_us, self._to_host_ns(t_board_us), exposed, reported)

    def _fill_to(self, index: int) -> list[Pulse]:
        assert self._t_first_us is not None
        filled = [
            self._pulse(k, self._t_first_us + k * self.period_us, None, False) for k in range(self.next_index, index)
        ]
        self.lost += len(filled)
        self.next_index = max(self.next_index, index)
        return filled

    def report(self, report: Report) -> list[Pulse]:
        """The pulses that a report completes: the gap before it, filled, then its own."""
        if report.index < self.next_index:
            self.out_of_order += 1
            return []
        self._t_first_us = report.t_board_us - report.index * self.period_us
        pulses = self._fill_to(report.index)
        pulses.append(self._pulse(report.index, report.t_board_us, report.exposed, True))
        self.next_index = report.index + 1
        return pulses

    def end(self, fired: int) -> list[Pulse]:
        """The run ended after ``fired`` pulses: fill the reports lost at its end. Nothing can be filled when not a
        single report arrived (no time is known)."""
        if self._t_first_us is None:
            self.lost += fired
            return []
        return self._fill_to(fired)
