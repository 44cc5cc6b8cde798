"""The browsers connected, and what is waiting to be sent to each: the latest message of each topic, no queue."""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from aiohttp import web

from .relay import FRAME_TOPICS, TOPICS

SLOTS = ("description", "frame") + tuple(t for t in TOPICS if t not in FRAME_TOPICS and t != "description")
"""A browser's slots, in the order they are sent: the frame set's (its ``pose``, then its ``markers``) after the
description."""

log = logging.getLogger(__name__)


class Browser:
    """One WebSocket: :meth:`offer` puts the latest message of a topic in its slot (replacing one not sent yet, which
    :attr:`replaced` counts), and :meth:`run` sends what the slots hold, in the order of :data:`~.relay.TOPICS`, as
    fast as the browser reads. The ``pose`` and ``markers`` of one frame set share a slot, so that what goes out is
    always both of the same frame set (the latest). A browser that reads slowly or not at all holds at most one
    message per topic here (and what its socket's buffers take), whatever the daemon's rate."""

    def __init__(self, ws: web.WebSocketResponse):
        self.ws = ws
        self.sent = self.replaced = 0
        self._waiting: dict[str, list[str]] = {}
        self._frame: int | None = None
        """The frame set whose messages the ``frame`` slot holds."""
        self._wake = asyncio.Event()
        self._sending = asyncio.Lock()

    def offer(self, topic: str, text: str, frame: int | None = None) -> None:
        """The latest message of ``topic``; for a frame set's (``frame`` given), the slot holds its messages as they
        come, and a new frame set's replaces them."""
        slot = "frame" if frame is not None else topic
        if frame is not None and frame == self._frame and slot in self._waiting:
            self._waiting[slot].append(text)
        else:
            self.replaced += slot in self._waiting
            self._waiting[slot] = [text]
        if frame is not None:
            self._frame = frame
        self._wake.set()

    @property
    def waiting(self) -> int:
        """Messages waiting for this browser (at most one per topic)."""
        return sum(map(len, self._waiting.values()))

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
                for slot in SLOTS:
                    for text in self._waiting.pop(slot, ()):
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
