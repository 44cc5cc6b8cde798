"""The control requests a browser sends over the WebSocket: the protocol's request JSON (docs/protocol.md,
"Control socket"), checked here and relayed to the daemon by :class:`~mocapd.daemon.client.Control`.

Only the commands of the display's controls are relayed (:data:`RELAYED`); those that act need the display's
operator token in the request's ``token``, which the web process checks before anything reaches the daemon, and
replaces by the daemon's own control token (read as ``mocapctl`` reads it). Every request gets the protocol's reply
JSON: a malformed one, an unknown command or a missing token get their error, and the daemon's refusals are passed
on as it gave them."""

from __future__ import annotations

import asyncio
import hmac
import logging

from mocapd.daemon.client import Control, NoAnswer, Refused
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages
from mocapd.daemon.wire.commands import COMMANDS

log = logging.getLogger(__name__)

RELAYED = ("record-start", "record-stop", "calibrate-subject", "calibrate-wand", "job", "cancel")
"""The commands a browser may send: those of the page's controls, and the job's progress."""
MAX_REQUEST_BYTES = 65536
"""A longer request from a browser is refused (``too-large``), as the daemon's default ``control.max_request_bytes``."""


class Commands:
    """Carries out the requests of browsers through ``control``; ``token`` is the operator token (None: nobody
    may act)."""

    def __init__(self, control: Control, token: str | None):
        self._control, self._token = control, token

    def authorised(self, token: str | None) -> bool:
        """Whether ``token`` is the operator token (compared in constant time)."""
        return self._token is not None and token is not None and hmac.compare_digest(token, self._token)

    async def answer(self, body: str | bytes) -> bytes:
        """The reply JSON to a request ``body``; the daemon's command runs in a thread, so that the event loop goes
        on sending frames meanwhile."""
        data = body.encode() if isinstance(body, str) else body
        try:
            request = messages.parse_request(data, max_bytes=MAX_REQUEST_BYTES)
        except messages.RequestError as e:
            return messages.reply_error(e.code, str(e))
        if request.cmd not in RELAYED:
            known = request.cmd in COMMANDS
            return messages.reply_error(
                "not-available" if known else "unknown-command",
                f"{request.cmd!r} is {'not relayed by mocapd web' if known else 'not a command'} "
                f"(the display relays: {', '.join(RELAYED)})",
            )
        if COMMANDS[request.cmd].act and not self.authorised(request.token):
            return messages.reply_error(
                "unauthorized",
                f"{request.cmd} needs the display's operator token (the one mocapd web printed at start, or its "
                "web.token_file)",
            )
        try:
            result = await asyncio.to_thread(self._control.call, request.cmd, request.args)
        except Refused as e:
            return messages.reply_error(e.code if e.code in messages.ERROR_CODES else "failed", e.message)
        except NoAnswer as e:
            return messages.reply_error("failed", f"the daemon did not answer: {e}")
        except MocapError as e:
            return messages.reply_error("failed", str(e))
        log.info("relayed %s %s", request.cmd, request.args)
        return messages.reply_ok(result)
