"""The browsers connected, and what is waiting to be sent to each: the latest message of each topic, no queue."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from aiohttp import web

from .relay import FRAME_TOPICS, TOPICS

SLOTS = ("description", "begun", "frame") + tuple(t for t in TOPICS if t not in FRAME_TOPICS and t != "description")
"""A browser's slots, in the order they are sent: after the description, the rest of the frame set whose first
message has gone out (``begun``), then the latest frame set (``frame``: its ``pose`` and ``markers``)."""

log = logging.getLogger(__name__)


class Waiting:
    """What waits to be sent to one browser: the latest message of each topic, no queue. The ``pose`` and
    ``markers`` of one frame set are kept together, so that what goes out is always both of a frame set: a newer
    frame set replaces the one waiting, but not the rest of one whose first message has gone out."""

    def __init__(self) -> None:
        self.replaced = 0
        self._slots: dict[str, list[str]] = {}
        self._frame: int | None = None
        """The frame set whose messages the ``frame`` slot holds."""
        self._begun: int | None = None
        """The frame set whose first message :meth:`take` has given out."""

    def offer(self, topic: str, text: str, frame: int | None = None) -> None:
        """The latest message of ``topic``; of a frame set's (``frame`` given), kept with the others of its set."""
        if frame is None:
            slot = topic
            self.replaced += len(self._slots.pop(slot, ()))
        elif frame == self._begun:
            slot = "begun"
        else:
            slot = "frame"
            if frame != self._frame:
                self.replaced += len(self._slots.pop(slot, ()))
                self._frame = frame
        self._slots.setdefault(slot, []).append(text)

    def take(self) -> list[str]:
        """The messages to send now, in the order of :data:`SLOTS`, and none of them waiting any longer."""
        out = []
        for slot in SLOTS:
            texts = self._slots.pop(slot, ())
            if texts and slot == "frame":
                self._begun = self._frame
            out.extend(texts)
        return out

    def __len__(self) -> int:
        return sum(map(len, self._slots.values()))


class Browser:
    """One WebSocket: :meth:`offer` puts the latest message of a topic in its :class:`Waiting`, and :meth:`run`
    sends what waits as fast as the browser reads. A browser that reads slowly or not at all holds at most one
    message per topic here (two of a frame set, and the rest of the one begun) and what its socket's buffers take,
    whatever the daemon's rate."""

    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.sent = 0
        self._waiting = Waiting()
        self._wake = asyncio.Event()
        self._sending = asyncio.Lock()

    def offer(self, topic: str, text: str, frame: int | None = None) -> None:
        self._waiting.offer(topic, text, frame)
        self._wake.set()

    @property
    def waiting(self) -> int:
        """Messages waiting for this browser."""
        return len(self._waiting)

    @property
    def replaced(self) -> int:
        """Messages replaced by newer ones before they were sent."""
        return self._waiting.replaced

    async def send(self, text: str) -> None:
        """Send ``text`` now (a reply), between two of the stream's messages."""
        async with self._sending:
            await self.ws.send_str(text)

    async def run(self) -> None:
        """Send the waiting messages until the WebSocket closes."""
        try:
            while not self.ws.closed:
                await self._wake.wait()
                self._wake.clear()
                while texts := self._waiting.take():
                    for text in texts:
                        await self.send(text)
                        self.sent += 1
        except ConnectionError:
            pass  # the browser went away; the WebSocket's handler forgets it


class Browsers:
    """Every browser connected; :meth:`deliver` offers a message of the stream to each. The latest ``description``
    is kept and offered to a browser as it connects; no frame set goes out before the first."""

    def __init__(self) -> None:
        self.connected: set[Browser] = set()
        self.description: str | None = None

    def add(self, browser: Browser) -> None:
        self.connected.add(browser)
        if self.description is not None:
            browser.offer("description", self.description)

    def remove(self, browser: Browser) -> None:
        self.connected.discard(browser)

    def deliver(self, topic: str, text: str, message: dict[str, Any]) -> None:
        if topic == "description":
            self.description = text
        elif self.description is None and topic in FRAME_TOPICS:
            return  # a browser learns the names before the frame sets (the daemon sends them every second)
        frame = message["frame"] if topic in FRAME_TOPICS else None
        for browser in self.connected:
            browser.offer(topic, text, frame)
