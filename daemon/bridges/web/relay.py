"""The daemon's stream, read through the client library in the event loop's thread as it comes: the messages the
browsers are to be sent, as JSON text."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

import orjson

from mocapd.daemon.client import Calibration, Description, Markers, Message, Pose, Status, Subscriber
from mocapd.daemon.core.errors import MocapError

from .pacing import Pacer

log = logging.getLogger(__name__)

TOPICS = ("description", "pose", "markers", "status", "calibration")
"""What the display subscribes to, in the order a browser is sent what is waiting for it."""
FRAME_TOPICS = ("pose", "markers")

Deliver = Callable[[str, str, dict[str, Any]], None]
"""``deliver(topic, text, message)``: a message to send, as its JSON text and its object."""


class Relay:
    """A :class:`~mocapd.daemon.client.Subscriber` of ``endpoint`` read in ``loop`` (from :meth:`start` to
    :meth:`stop`), which calls ``deliver`` for each message the browsers are to be sent: of the frame sets
    (``pose``, ``markers``) those :class:`Pacer` takes at ``rate_hz``, the ``description`` when it differs from the
    last, every ``status`` and ``calibration``. The subscriber's socket reconnects by itself when the daemon comes
    back. A malformed message is logged and skipped. Its receive queue is ``rcvhwm`` messages: the web process, not
    the daemon, drops what it cannot take (ZeroMQ's PUB never waits)."""

    def __init__(
        self, endpoint: str, loop: asyncio.AbstractEventLoop, deliver: Deliver, *, rate_hz: float, rcvhwm: int = 1000
    ):
        self.endpoint, self.received, self.malformed = endpoint, 0, 0
        self._loop, self._deliver, self._pacer = loop, deliver, Pacer(rate_hz)
        self._subscriber = Subscriber(endpoint, TOPICS, rcvhwm=rcvhwm)
        self._description: dict[str, Any] | None = None

    def start(self) -> Relay:
        """Read in the loop, which must be running in this thread."""
        self._subscriber.attach(self._loop, self._hand_over, self._skipped)
        return self

    def _skipped(self, e: MocapError) -> None:
        self.malformed += 1
        log.warning("skipped a message from %s: %s", self.endpoint, e)

    def _hand_over(self, message: Message) -> None:
        self.received += 1
        topic, raw = _TOPIC_OF[type(message)], dict(message.raw)
        if topic in FRAME_TOPICS and not self._pacer.take(raw["frame"], message.t_receive_ns):
            return
        if topic == "description":
            if raw == self._description:
                return
            self._description = raw
        self._deliver(topic, orjson.dumps(raw).decode(), raw)

    def stop(self) -> None:
        """Stop reading and close the subscriber."""
        self._subscriber.detach(self._loop)
        self._subscriber.close()


_TOPIC_OF = {Description: "description", Pose: "pose", Markers: "markers", Status: "status", Calibration: "calibration"}
