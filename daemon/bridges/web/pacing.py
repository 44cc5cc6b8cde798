"""Which frame sets go to the browsers: at most ``rate_hz`` of them a second, each as soon as it arrives."""

from __future__ import annotations


class Pacer:
    """Chooses frame sets to forward at ``rate_hz`` on average, without delaying any: a frame set that arrives when
    one is due is taken at once, and the next is due one period after the last due time (so that a daemon rate that
    is not a multiple of the display's still averages ``rate_hz``), but never earlier than half a period from now
    (after a pause, frames are not sent in a burst to catch up). The ``pose`` and ``markers`` of one frame set share
    its decision: :meth:`take` is asked for each message with the frame set's number."""

    def __init__(self, rate_hz: float):
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_ns = round(1e9 / rate_hz)
        self._due_ns: int | None = None
        self._decided: int | None = None
        self._chosen: int | None = None

    def take(self, frame: int, now_ns: int) -> bool:
        """Whether the message of frame set ``frame`` (received at ``now_ns``, ns of a monotonic clock) goes out. The
        first message of a frame set decides for it; a frame number other than the last decided one is a new set
        (a lower one is a new run of the daemon)."""
        if frame != self._decided:
            self._decided = frame
            if self._due_ns is None or now_ns >= self._due_ns:
                base = now_ns if self._due_ns is None else self._due_ns
                self._due_ns = max(base + self.period_ns, now_ns + self.period_ns // 2)
                self._chosen = frame
            else:
                self._chosen = None
        return frame == self._chosen
