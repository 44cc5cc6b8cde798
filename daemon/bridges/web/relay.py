"""The daemon's stream, read through the client library in a thread of its own and handed to the event loop: the
messages the browsers are to be sent, as JSON text."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable
from typing import Any

import orjson

from mocapd.daemon.client import Calibration, Description, Markers, Message, Pose, Status, Subscriber
from mocapd.daemon.core.errors import ProtocolError

from .pacing import Pacer

log = logging.getLogger(__name__)

TOPICS = ("description", "pose", "markers", "status", "calibration")
"""What the display subscribes to, in the order a browser is sent what is waiting for it."""
FRAME_TOPICS = ("pose", "markers")
POLL_S = 0.25
"""The relay's thread looks this often whether it is to stop."""

Deliver = Callable[[str, str, dict[str, Any]], None]
"""``deliver(topic, text, message)``: a message to send, as its JSON text and its object."""


class Relay:
    """A :class:`~mocapd.daemon.client.Subscriber` of ``endpoint`` in a thread, which calls ``deliver`` in ``loop``
    for each message the browsers are to be sent: of the frame sets (``pose``, ``markers``) those :class:`Pacer`
    takes at ``rate_hz``, the ``description`` when it differs from the last, every ``status`` and
    ``calibration``. The subscriber's socket reconnects by itself when the daemon comes back. A malformed message
    is logged and skipped. Its receive queue is ``rcvhwm`` messages: the web process, not the daemon, drops what it
    cannot take (ZeroMQ's PUB never waits)."""

    def __init__(
        self, endpoint: str, loop: asyncio.AbstractEventLoop, deliver: Deliver, *, rate_hz: float, rcvhwm: int = 1000
    ):
        self.endpoint, self.received, self.malformed = endpoint, 0, 0
        self._loop, self._deliver, self._pacer = loop, deliver, Pacer(rate_hz)
        self._subscriber = Subscriber(endpoint, TOPICS, rcvhwm=rcvhwm)
        self._description: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="web-relay", daemon=True)

    def start(self) -> Relay:
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    message = self._subscriber.receive(POLL_S)
                except ProtocolError as e:
                    self.malformed += 1
                    log.warning("skipped a message from %s: %s", self.endpoint, e)
                    continue
                if message is not None:
                    self._hand_over(message)
        finally:
            self._subscriber.close()

    def _hand_over(self, message: Message) -> None:
        self.received += 1
        topic, raw = _TOPIC_OF[type(message)], dict(message.raw)
        if topic in FRAME_TOPICS and not self._pacer.take(raw["frame"], message.t_receive_ns):
            return
        if topic == "description":
            if raw == self._description:
                return
            self._description = raw
        self._loop.call_soon_threadsafe(self._deliver, topic, orjson.dumps(raw).decode(), raw)

    def stop(self) -> None:
        """Stop the thread and close the subscriber (within :data:`POLL_S`)."""
        self._stop.set()
        self._thread.join()


_TOPIC_OF = {Description: "description", Pose: "pose", Markers: "markers", Status: "status", Calibration: "calibration"}
