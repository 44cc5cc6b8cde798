"""What the real camera backends share besides the interface of :mod:`.camera`: typed URL parameters, frame
counters that wrap, and the record that a backend's ``discover()`` returns.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping
from urllib.parse import parse_qsl, urlsplit

from mocapd.daemon.core.errors import ConfigError

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Found:
    """A device that a backend's ``discover()`` found."""

    url: str
    """The URL that opens it, e.g. ``aravis://Basler-21234567``."""
    description: str
    """Vendor, model, serial number and connection, for a person."""


def url_params(url: str, parsers: Mapping[str, Callable[[str], object]]) -> dict[str, object]:
    """The query parameters of a device URL, each value parsed by ``parsers[key]``. An unknown, repeated or
    malformed parameter is a :class:`ConfigError` that names the URL, the key and what was expected."""
    values: dict[str, object] = {}
    for key, text in parse_qsl(urlsplit(url).query, keep_blank_values=True):
        if key not in parsers:
            raise ConfigError(f"{url}: unknown parameter {key!r} (known: {', '.join(sorted(parsers))})")
        if key in values:
            raise ConfigError(f"{url}: parameter {key!r} is given twice")
        try:
            values[key] = parsers[key](text)
        except ValueError as e:
            raise ConfigError(f"{url}: parameter {key}={text!r}: {e}") from e
    return values


def positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise ValueError("expected a positive integer")
    return value


def positive_number(text: str) -> float:
    value = float(text)
    if not value > 0 or value == float("inf"):
        raise ValueError("expected a positive number")
    return value


def size_px(text: str) -> tuple[int, int]:
    """``"640x480"`` → ``(640, 480)`` (width, height) px."""
    width, sep, height = text.partition("x")
    if not sep:
        raise ValueError("expected WIDTHxHEIGHT, e.g. 640x480")
    return positive_int(width), positive_int(height)


def flag(text: str) -> bool:
    """``1``/``0``, ``true``/``false``, ``yes``/``no``."""
    lowered = text.lower()
    if lowered not in ("1", "0", "true", "false", "yes", "no"):
        raise ValueError("expected 1 or 0")
    return lowered in ("1", "true", "yes")


class FrameCounter:
    """Turns a device's frame counter, which may wrap, into a frame id that only grows.

    ``period`` is how many values the raw counter takes before it repeats: 65535 for GigE Vision's 16-bit block
    id (1..65535, 0 is skipped), 2**32 for V4L2's sequence number, None for a counter that never wraps. A raw value
    above ``period`` shows the counter is wider than that (GigE Vision 2 extended ids): it is then taken as never
    wrapping. The same raw value twice in a row is the same frame: :meth:`unwrap` returns None. A counter that
    jumps back by more than half a period (or at all, when it does not wrap) was restarted by the device: the id
    goes on by one. The first frame keeps the device's own number; after :meth:`restart` (the device was opened
    again) the next frame continues from the last id + 1.
    """

    def __init__(self, period: int | None):
        self.period = period
        self._last_raw: int | None = None
        self._id: int | None = None

    def restart(self) -> None:
        """The device's counter starts again: the next frame continues from the last id."""
        self._last_raw = None

    def unwrap(self, raw: int) -> int | None:
        """The frame id for the device's counter value ``raw``, or None for a repeat of the last frame."""
        if self.period is not None and raw > self.period:
            self.period = None
        last = self._last_raw
        self._last_raw = raw
        if last is None:
            self._id = raw if self._id is None else self._id + 1
            return self._id
        step = raw - last if self.period is None else (raw - last) % self.period
        if step == 0:
            return None
        if step < 0 or (self.period is not None and step > self.period // 2):
            log.warning("frame counter went back from %d to %d: the device restarted it", last, raw)
            step = 1
        self._id += step
        return self._id
