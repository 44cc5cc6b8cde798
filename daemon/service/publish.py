"""The ZeroMQ PUB sink: every message of ``daemon/wire/messages.py`` goes out here (docs/protocol.md).

A sink never blocks the pipeline. Every send is non-blocking; ZeroMQ queues at most ``publish.send_hwm``
messages per subscriber and drops the rest for that subscriber alone, so one subscriber that stops reading costs
the others nothing. ZeroMQ does not say when it drops for a subscriber: a subscriber sees its own losses as gaps
in ``frame``. What the socket refuses outright is counted in :attr:`Publisher.dropped`.

The ``description`` message is sent at once when it changes and again every ``publish.description_interval_s``,
so that a subscriber that joins late learns the names within that time: its owner, the processing worker
(:mod:`.process_worker`), calls :meth:`Publisher.tick` between requests.
"""

from __future__ import annotations

import logging

import zmq

from mocapd.daemon.core.config import PublishConfig
from mocapd.daemon.wire import messages

from .sockets import BoundSocket

log = logging.getLogger(__name__)


class Publisher(BoundSocket):
    """The PUB socket (:class:`~mocapd.daemon.service.sockets.BoundSocket`: ``context``, ``close()``, ``with``). Not
    thread-safe: one thread publishes."""

    def __init__(self, settings: PublishConfig = PublishConfig(), *, context: zmq.Context | None = None):
        super().__init__(zmq.PUB, settings, section="publish", context=context, options={zmq.SNDHWM: settings.send_hwm})
        self.settings = settings
        self.sent = 0
        """Messages handed to ZeroMQ."""
        self.dropped = 0
        """Messages the socket refused (it never waits)."""
        self._description: list[bytes] | None = None
        self._description_due_s = 0.0

    def publish(self, frames: list[bytes]) -> bool:
        """Send one message (``[topic, json]`` from :mod:`~mocapd.daemon.wire.messages`) without waiting; False when
        it was dropped."""
        try:
            self.socket.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
        except zmq.Again:
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def describe(self, description: messages.Description, *, now_s: float) -> None:
        """Set the description; it is sent now when it changed (``now_s``: ``time.monotonic()``)."""
        frames = messages.description(description)
        if frames != self._description:
            self._description = frames
            self._send_description(now_s)

    def tick(self, *, now_s: float) -> None:
        """Re-send the description when it is due (call it from the publishing loop)."""
        if self._description is not None and now_s >= self._description_due_s:
            self._send_description(now_s)

    def _send_description(self, now_s: float) -> None:
        self.publish(self._description)
        self._description_due_s = now_s + self.settings.description_interval_s
