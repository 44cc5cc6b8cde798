"""The HTTP server of the display (aiohttp): the page and its files, the cameras, and the WebSocket that carries the
daemon's stream to each browser and its control requests back (docs/web.md)."""

from __future__ import annotations

import asyncio
import dataclasses
import logging
from pathlib import Path
from urllib.parse import urlsplit

from aiohttp import WSCloseCode, WSMsgType, web

from mocapd.daemon.client import Control

from .browsers import Browser, Browsers
from .cameras import cameras_json
from .commands import MAX_REQUEST_BYTES, Commands
from .relay import Relay

log = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
HEARTBEAT_S = 30.0
"""A browser that answers no WebSocket ping for this long is disconnected."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """What the display serves: the daemon's ``publish`` and ``control`` endpoints and its control token files
    (for the relayed commands), the display's ``rate_hz``, its operator ``token`` (None: view only) and the
    ``calibration`` file whose cameras the 3-D view shows (None: none)."""

    publish: str
    control: str
    daemon_token_files: tuple[Path, ...]
    rate_hz: float = 60.0
    token: str | None = None
    calibration: str | None = None


BROWSERS = web.AppKey("browsers", Browsers)
COMMANDS = web.AppKey("commands", Commands)
SETTINGS = web.AppKey("settings", Settings)
RELAY = web.AppKey("relay", Relay)
CAMERAS = web.AppKey("cameras", dict)


def application(settings: Settings) -> web.Application:
    """The display's application; it subscribes to the daemon when it starts, and stops when it is cleaned up."""
    app = web.Application()
    app[SETTINGS], app[BROWSERS] = settings, Browsers()
    app[COMMANDS] = Commands(Control(settings.control, token_files=settings.daemon_token_files), settings.token)
    app[CAMERAS] = cameras_json(settings.calibration)
    app.router.add_get("/", _page)
    app.router.add_get("/ws", _websocket)
    app.router.add_get("/cameras", _cameras)
    app.router.add_static("/static", STATIC)
    app.on_startup.append(_subscribe)
    app.on_shutdown.append(_disconnect)
    app.on_cleanup.append(_unsubscribe)
    return app


async def _subscribe(app: web.Application) -> None:
    settings, browsers = app[SETTINGS], app[BROWSERS]

    def deliver(topic: str, text: str, message: dict) -> None:
        browsers.deliver(topic, text, message)
        result = message.get("result") if topic == "calibration" and message.get("phase") == "done" else None
        if result and result.get("path"):  # a live calibration was loaded: its cameras are the rig's now
            app[CAMERAS] = cameras_json(result["path"])

    app[RELAY] = Relay(settings.publish, asyncio.get_running_loop(), deliver, rate_hz=settings.rate_hz).start()


async def _disconnect(app: web.Application) -> None:
    """Close every browser's WebSocket (going away: the page reconnects to the next server)."""
    for browser in list(app[BROWSERS].connected):
        await browser.ws.close(code=WSCloseCode.GOING_AWAY, message=b"mocapd web is stopping")


async def _unsubscribe(app: web.Application) -> None:
    app[RELAY].stop()


async def _page(request: web.Request) -> web.FileResponse:
    return web.FileResponse(STATIC / "index.html")


async def _cameras(request: web.Request) -> web.Response:
    return web.json_response(request.app[CAMERAS])


def _same_origin(request: web.Request) -> bool:
    """Whether the WebSocket is opened by a page of this server (a browser always says its page's ``Origin``; a
    page of another site may not read the stream)."""
    origin = request.headers.get("Origin")
    return origin is None or urlsplit(origin).netloc == request.host


async def _websocket(request: web.Request) -> web.WebSocketResponse:
    if not _same_origin(request):
        raise web.HTTPForbidden(text=f"a page of {request.headers['Origin']} may not open the display's WebSocket")
    ws = web.WebSocketResponse(heartbeat=HEARTBEAT_S, max_msg_size=4 * MAX_REQUEST_BYTES)
    await ws.prepare(request)
    browsers, commands = request.app[BROWSERS], request.app[COMMANDS]
    browser = Browser(ws)
    browsers.add(browser)
    sender = asyncio.create_task(browser.run())
    log.info("browser %s connected (%d now)", request.remote, len(browsers.connected))
    try:
        async for message in ws:
            if message.type in (WSMsgType.TEXT, WSMsgType.BINARY):
                await browser.send((await commands.answer(message.data)).decode())
    except ConnectionResetError:
        pass
    finally:
        browsers.remove(browser)
        sender.cancel()
        log.info("browser %s gone (%d left)", request.remote, len(browsers.connected))
    return ws
