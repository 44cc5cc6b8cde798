"""Other programs' event markers into the daemon: every LSL stream of type ``Markers`` on the network liblsl sees (a
stimulus program's, an EMG or EEG recorder's) is read, and each of its samples becomes the daemon's ``event``
command (docs/protocol.md): its first channel the label, its LSL time mapped onto the daemon's clock
(:func:`daemon_time_ns`) the ``t_ns``, the stream's name the ``source``. The daemon publishes each on its ``event``
topic and keeps it with the session being recorded, so ``mocapd export`` writes it among the C3D's events.
"""

from __future__ import annotations

import logging
import threading
import time

import pylsl

from mocapd.daemon.client import Control, MocapError

log = logging.getLogger(__name__)

MARKERS_TYPE = "Markers"
"""The stream type of event markers (the XDF convention)."""
RESOLVE_INTERVAL_S = 1.0
"""A new Markers stream is found within about this long."""
RESOLVE_WAIT_S = 0.2
"""How long each look for streams waits for their answers."""
POLL_S = 0.01
"""The inlets are read this often: an event reaches the daemon within about this long of its push."""


def daemon_time_ns(lsl_time_s: float, offset_s: float) -> int:
    """The daemon's time (CLOCK_MONOTONIC, ns) of a sample's LSL time ``lsl_time_s`` on this host's liblsl clock,
    ``offset_s`` being ``local_clock() − monotonic`` (:func:`.clock.offset_s`)."""
    return round((lsl_time_s - offset_s) * 1e9)


class EventInlets:
    """The Markers streams, read in a thread of their own (:meth:`run`, until :meth:`halt`) and sent to the daemon
    through ``control``; ``offset_s`` maps liblsl's clock onto the daemon's. A stream's own clock is corrected to this
    host's by liblsl (``proc_clocksync``). A stream that goes away is dropped; one that comes back is read again. A
    refused or unanswered event is logged and counted (:attr:`failed`); it never stops the bridge."""

    def __init__(self, control: Control, *, offset_s: float):
        self._control, self._offset_s = control, offset_s
        self._inlets: dict[str, tuple[pylsl.StreamInlet, str]] = {}
        self._unread: set[str] = set()
        """The streams that are not of strings (named in the log once)."""
        self._halt = threading.Event()
        self.sent = 0
        """Events the daemon took."""
        self.failed = 0
        """Events it refused, or did not answer."""

    def halt(self) -> None:
        self._halt.set()

    def run(self) -> None:
        next_resolve = 0.0
        while not self._halt.is_set():
            if time.monotonic() >= next_resolve:
                self._resolve()
                next_resolve = time.monotonic() + RESOLVE_INTERVAL_S
            for uid, (inlet, name) in list(self._inlets.items()):
                try:
                    samples, stamps = inlet.pull_chunk(timeout=0.0)
                except pylsl.LostError:
                    log.info("events: the Markers stream %r is gone", name)
                    del self._inlets[uid]
                    continue
                for sample, stamp in zip(samples, stamps):
                    self._send(str(sample[0]) if sample else "", stamp, name)
            self._halt.wait(POLL_S)
        for inlet, _ in self._inlets.values():
            inlet.close_stream()

    def _resolve(self) -> None:
        for info in pylsl.resolve_byprop("type", MARKERS_TYPE, minimum=0, timeout=RESOLVE_WAIT_S):
            if info.uid() in self._inlets or info.uid() in self._unread:
                continue
            if info.channel_format() != pylsl.cf_string:
                log.warning("events: the Markers stream %r is not of strings: not read", info.name())
                self._unread.add(info.uid())
                continue
            inlet = pylsl.StreamInlet(info, processing_flags=pylsl.proc_clocksync)
            inlet.open_stream(timeout=RESOLVE_WAIT_S)
            self._inlets[info.uid()] = (inlet, info.name())
            log.info("events: reading the Markers stream %r of %s", info.name(), info.hostname())

    def _send(self, label: str, stamp: float, source: str) -> None:
        if not label:
            log.warning("events: an empty marker from %r: not sent", source)
            self.failed += 1
            return
        try:
            self._control.event(label[:255], t_ns=daemon_time_ns(stamp, self._offset_s), source=source[:255])
            self.sent += 1
        except MocapError as e:
            self.failed += 1
            log.warning("events: %r from %r not taken: %s", label, source, e)
