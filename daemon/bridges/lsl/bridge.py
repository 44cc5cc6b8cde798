"""The ``mocapd lsl`` process: a :class:`~mocapd.daemon.bridges.feed.Feed` in the main thread pushing each frame
into the two outlets (:mod:`.streams`), stamped with its trigger time on liblsl's clock (:mod:`.clock`), until
SIGTERM or SIGINT; beside it a thread sending other programs' event markers to the daemon (:mod:`.events`). The
outlets are made once the daemon's ``description`` is in, and made again when its names change (a stream's channels
cannot change)."""

from __future__ import annotations

import logging
import os
import signal
import tempfile
import threading
from importlib.metadata import version
from pathlib import Path

import pylsl

from mocapd.daemon.client import Control, Description

from ..feed import Feed, Frame, conform
from . import clock, streams
from .events import EventInlets

log = logging.getLogger(__name__)

LOCAL_CONFIG = "[multicast]\nResolveScope = machine\n"
"""liblsl's configuration without ``allow_remote``: discovery answers on this host only."""
CONFIG_ENV = "LSLAPICFG"


def _local_only() -> None:
    """Point liblsl at :data:`LOCAL_CONFIG` unless ``$LSLAPICFG`` names a configuration already (liblsl reads it
    when it is first used: when the first outlet is made)."""
    if os.environ.get(CONFIG_ENV):
        log.info("liblsl configuration: %s", os.environ[CONFIG_ENV])
        return
    path = Path(tempfile.gettempdir()) / f"mocapd-lsl-{os.getuid()}.cfg"
    path.write_text(LOCAL_CONFIG)
    os.environ[CONFIG_ENV] = str(path)


class Outlets:
    """The two outlets for the latest description, and the pushes."""

    def __init__(self, *, name: str, source_id: str, rate_hz: float):
        self.name, self.source_id, self.rate_hz = name, source_id, rate_hz
        self.software = f"mocapd {version('mocapd')}"
        self.offset_s = clock.offset_s()
        self.layout = None
        self.outlets = None
        self.pushed = 0
        log.info("LSL time = trigger time + %.9f s", self.offset_s)

    def on_description(self, d: Description) -> None:
        layout = streams.Layout.of(d)
        if layout == self.layout:
            return
        kw = {"name": self.name, "source_id": self.source_id, "rate_hz": self.rate_hz, "software": self.software}
        self.outlets = (
            pylsl.StreamOutlet(streams.markers_info(layout, **kw)),
            pylsl.StreamOutlet(streams.segments_info(layout, **kw)),
        )
        self.layout = layout
        log.info(
            "outlets %s-markers and %s-segments: %d markers, %d segments, %d joints at %g Hz",
            self.name,
            self.name,
            len(layout.markers),
            len(layout.segments),
            len(layout.joints),
            self.rate_hz,
        )

    def on_frame(self, frame: Frame) -> None:
        if self.outlets is None:
            return  # before the description
        frame = conform(frame, self.layout.markers, self.layout.segments, self.layout.joints)
        if frame is None:
            return  # of another description than the outlets'
        t = clock.lsl_time_s(frame.t_trigger_ns, self.offset_s)
        markers, segments = self.outlets
        markers.push_sample(streams.markers_sample(frame), t)
        segments.push_sample(streams.segments_sample(frame), t)
        self.pushed += 1


def run(*, publish: str, name: str, source_id: str, rate_hz: float, allow_remote: bool, control: Control | None) -> int:
    """Push the daemon publishing on ``publish`` into LSL until a signal, and with ``control`` send the event
    markers of other programs' Markers streams to it (:mod:`.events`); 0."""
    if not allow_remote:
        _local_only()
    outlets = Outlets(name=name, source_id=source_id, rate_hz=rate_hz)
    feed = Feed(publish, on_frame=outlets.on_frame, on_description=outlets.on_description)
    inlets = None if control is None else EventInlets(control, offset_s=outlets.offset_s)
    reader = None if inlets is None else threading.Thread(target=inlets.run, name="lsl-events", daemon=True)
    previous = {sig: signal.signal(sig, lambda *_: feed.halt()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        if reader is not None:
            reader.start()
        feed.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if reader is not None:
            inlets.halt()
            reader.join(5.0)
    events = "" if inlets is None else f", {inlets.sent} events sent ({inlets.failed} not taken)"
    log.info("stopped after %d samples pushed%s", outlets.pushed, events)
    return 0
