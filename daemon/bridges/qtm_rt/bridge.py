"""The ``mocapd qtm-rt`` process: the :class:`~.server.Server` in an asyncio loop in the main thread, fed by a
:class:`~mocapd.daemon.bridges.feed.Feed` attached to the same loop (each frame is parsed, encoded and sent in one
thread, as it comes), until SIGTERM or SIGINT."""

from __future__ import annotations

import asyncio
import logging
import signal
from importlib.metadata import version

from ..feed import Feed
from .server import Server

log = logging.getLogger(__name__)


async def _serve(server: Server, publish: str, host: str, port: int) -> None:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await server.start(host, port)
    feed = Feed(
        publish, on_frame=server.on_frame, on_description=server.on_description, on_status=server.on_status
    ).attach(loop)
    try:
        await stop.wait()
    finally:
        feed.detach()
        await server.close()
        log.info("stopped after %s", ", ".join(f"{k} {v}" for k, v in server.counters.items()))


def run(*, publish: str, host: str, port: int, rate_hz: float, max_clients: int, send_buffer_bytes: int) -> int:
    """Serve the daemon publishing on ``publish`` to QTM RT clients on ``host``:``port`` until a signal; 0."""
    server = Server(
        rate_hz=rate_hz,
        max_clients=max_clients,
        send_buffer_bytes=send_buffer_bytes,
        software=f"mocapd {version('mocapd')}",
    )
    asyncio.run(_serve(server, publish, host, port))
    return 0
