"""Trigger board URLs: a registry from scheme to port source, in the spirit of pyserial's ``serial_for_url``.

- ``serial:///dev/ttyACM0`` (optionally ``?baudrate=115200``): a board on a serial port; use the stable
  ``/dev/serial/by-id/...`` path where there is one, so that a re-plugged board is found again.
- ``sim-trigger://`` (optionally ``?seed=1&garble=0.01&lose=0.01&stall_after=100&stall_s=1&drift_ppm=50``): the
  board emulator of :mod:`mocapd.sim.trigger_emulator`, on a real pseudo-terminal.

A *port source* opens the port, and opens it again after the device was lost; closing the source releases what it
owns (the emulator for ``sim-trigger://``). A scheme is an entry point of the group ``mocapd.triggers``
(:mod:`mocapd.drivers.registry`): ``serial`` is :func:`open_serial`; the simulator declares ``sim-trigger``.
"""

from __future__ import annotations

from typing import Protocol
from urllib.parse import SplitResult, parse_qs, urlsplit

import serial

from mocapd.daemon.core.errors import ConfigError, DeviceLost

from ..registry import TRIGGERS, registered
from .protocol import BAUD_RATE


class PortSource(Protocol):
    """Where a trigger board's byte stream comes from."""

    description: str

    def open(self) -> serial.SerialBase:
        """Open the port; raises :class:`DeviceLost` when the device is not there (yet)."""

    def close(self) -> None:
        """Release whatever the source owns."""


def url_query(url: SplitResult, allowed: dict[str, type]) -> dict[str, object]:
    """The query of ``url`` as typed values: ``allowed`` maps each permitted key to its type. An unknown key, a
    repeated key or a value of the wrong type is a :class:`ConfigError` naming the URL and the key."""
    values: dict[str, object] = {}
    for key, items in parse_qs(url.query, keep_blank_values=True, strict_parsing=bool(url.query)).items():
        if key not in allowed:
            raise ConfigError(f"{url.geturl()}: unknown parameter {key!r} (expected one of {sorted(allowed)})")
        if len(items) != 1:
            raise ConfigError(f"{url.geturl()}: parameter {key!r} given {len(items)} times")
        try:
            values[key] = allowed[key](items[0])
        except ValueError as e:
            raise ConfigError(
                f"{url.geturl()}: parameter {key!r} = {items[0]!r} is not a {allowed[key].__name__}"
            ) from e
    return values


def port_source(url: str) -> PortSource:
    """The port source for a trigger board URL. Raises :class:`ConfigError` for an unknown scheme or a bad URL."""
    parts = urlsplit(url)
    schemes = registered(TRIGGERS)
    if parts.scheme not in schemes:
        raise ConfigError(f"{url}: unknown trigger board scheme {parts.scheme!r} (known: {sorted(schemes)})")
    return schemes[parts.scheme].load()(parts)


class SerialDeviceSource:
    """A board on a serial device node, opened exclusively (a second reader would steal lines)."""

    def __init__(self, path: str, baudrate: int) -> None:
        self.path = path
        self.baudrate = baudrate
        self.description = f"serial port {path}"

    def open(self) -> serial.SerialBase:
        try:
            return serial.Serial(self.path, self.baudrate, exclusive=True)
        except serial.SerialException as e:
            raise DeviceLost(f"{self.description}: cannot open: {e}") from e

    def close(self) -> None:
        """Nothing to release: the port itself is closed by its reader."""


def open_serial(url: SplitResult) -> PortSource:
    """``serial:///path/to/device`` (optionally ``?baudrate=N``): a board on a serial device node."""
    if url.netloc or not url.path:
        raise ConfigError(f"{url.geturl()}: expected serial:///path/to/device (three slashes)")
    query = url_query(url, {"baudrate": int})
    baudrate = query.get("baudrate", BAUD_RATE)
    if not isinstance(baudrate, int) or baudrate <= 0:
        raise ConfigError(f"{url.geturl()}: baudrate must be a positive integer")
    return SerialDeviceSource(url.path, baudrate)
