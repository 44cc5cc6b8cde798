"""The control server: a ZeroMQ REP socket that answers every request (docs/protocol.md, "Control socket").

Commands are dispatched by name to handlers the runtime registers (:meth:`ControlServer.register`), each taking
the request's ``args`` (already checked against the command's :class:`Command` spec) and returning a JSON value.
Every documented command exists from the start and answers ``not-available`` until a handler is registered;
:func:`attach` registers them all against a :class:`Daemon` (the runtime).

Nothing a client sends stops the server or leaves a request unanswered: malformed JSON, unknown commands, wrong
argument types and oversized requests get error replies; a handler that raises a
:class:`~mocapd.daemon.errors.MocapError` gets a ``failed`` reply, and any other exception an ``internal`` one
(with its traceback in the log). Requests beyond 16 × ``control.max_request_bytes`` (at least 16 MiB) are cut off by
ZeroMQ itself, which drops that connection instead of reading them.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import zmq

from . import messages
from .config import ControlConfig
from .errors import MocapError
from .messages import RequestError
from .sockets import BoundSocket

log = logging.getLogger(__name__)

Handler = Callable[[dict[str, Any]], Any]
_JSON_TYPES = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}


@dataclasses.dataclass(frozen=True)
class Command:
    """A control command: its arguments (name → Python type of the JSON value: ``str``, ``int``, ``float``
    (an integer is accepted) or ``bool``), which of them are required, and a line of help."""
    name: str
    help: str
    args: Mapping[str, type] = dataclasses.field(default_factory=dict)
    required: tuple[str, ...] = ()

    def check(self, args: dict[str, Any]) -> dict[str, Any]:
        """``args`` if they fit the spec; RequestError ``bad-args`` naming the first that does not."""
        for name in sorted(set(args) - set(self.args)):
            known = ", ".join(self.args) or "none"
            raise RequestError("bad-args", f"{self.name}: unknown argument {name[:40]!r} (arguments: {known})")
        for name in self.required:
            if name not in args:
                raise RequestError("bad-args", f"{self.name}: argument {name!r} is required")
        for name, value in args.items():
            want = self.args[name]
            if want is bool:
                ok = isinstance(value, bool)
            else:                                      # JSON true/false is not a number here
                ok = isinstance(value, (int, float) if want is float else want) and not isinstance(value, bool)
            if not ok:
                raise RequestError("bad-args", f"{self.name}: {name}: expected {_JSON_TYPES[want]}, got "
                                               f"{type(value).__name__}")
        return args


COMMANDS = {c.name: c for c in (
    Command("status", "the daemon's status (rates, drops, latency, cameras)"),
    Command("description", "segment, joint, marker and camera names"),
    Command("calibrate-subject", "capture static frames, auto-label them and store the subject",
            {"frames": int, "path": str}),
    Command("load-subject", "load a subject file", {"path": str}, ("path",)),
    Command("load-calibration", "load a camera calibration file", {"path": str}, ("path",)),
    Command("calibrate-wand", "capture the wand (and the L-frame) for some seconds, solve the rig's calibration and "
                              "load it (progress on the calibration topic)",
            {"seconds": float, "output": str, "report": str, "wand_mm": str, "lframe_mm": str, "refine": bool,
             "warn_px": float}, ("seconds",)),
    Command("record-start", "start recording a session (named by the date and time unless given a name)",
            {"name": str}),
    Command("record-stop", "stop recording"),
    Command("shutdown", "stop the daemon"),
)}
"""Every command of the protocol, by name (docs/protocol.md, "Commands")."""


class CommandError(MocapError):
    """Raised by a handler to answer with a given error ``code`` (``not-available``, ``bad-args``, ``failed``)."""

    def __init__(self, code: str, message: str):
        if code not in messages.ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code


def not_available(name: str) -> Handler:
    """A handler that answers ``not-available``."""
    def handler(args: dict[str, Any]) -> Any:
        raise CommandError("not-available", f"{name} is not available in this daemon yet")
    return handler


class ControlServer(BoundSocket):
    """The REP socket and its handlers (:class:`~mocapd.daemon.sockets.BoundSocket`: ``context``, ``close()``,
    ``with``). Serve it from one thread: :meth:`serve` until an event is set, or :meth:`serve_once`."""

    def __init__(self, settings: ControlConfig = ControlConfig(), *, context: zmq.Context | None = None):
        super().__init__(zmq.REP, settings, section="control", context=context,
                         options={zmq.MAXMSGSIZE: max(16 * settings.max_request_bytes, 16 << 20)})
        self.max_request_bytes = settings.max_request_bytes
        self._handlers: dict[str, Handler] = {name: not_available(name) for name in COMMANDS}
        self.requests = 0
        self.errors = 0
        """Requests answered with an error."""

    def register(self, name: str, handler: Handler) -> None:
        """Let ``handler(args) -> result`` answer the command ``name`` (one of :data:`COMMANDS`)."""
        if name not in COMMANDS:
            raise ValueError(f"control: {name!r} is not a command of the protocol ({', '.join(COMMANDS)})")
        self._handlers[name] = handler

    def handle(self, body: bytes) -> bytes:
        """The reply to one request (what :meth:`serve_once` sends back)."""
        self.requests += 1
        try:
            request = messages.parse_request(body, max_bytes=self.max_request_bytes)
            command = COMMANDS.get(request.cmd)
            if command is None:
                raise RequestError("unknown-command", f"unknown command {request.cmd[:40]!r} (commands: "
                                                      f"{', '.join(COMMANDS)})")
            result = self._handlers[command.name](command.check(request.args))
            return messages.reply_ok(result)
        except RequestError as e:
            return self._error(e.code, str(e))
        except CommandError as e:
            return self._error(e.code, str(e))
        except MocapError as e:
            return self._error("failed", str(e))
        except Exception as e:                        # a bug in a handler: answer, log, and stay up
            log.exception("control: %s failed", body[:80])
            return self._error("internal", f"internal error: {type(e).__name__}: {e}")

    def _error(self, code: str, message: str) -> bytes:
        self.errors += 1
        log.debug("control: %s: %s", code, message)
        return messages.reply_error(code, message)

    def serve_once(self, *, timeout_s: float) -> bool:
        """Answer one request if one comes within ``timeout_s``; False when none came."""
        if not self.socket.poll(int(timeout_s * 1000)):
            return False
        frames = self.socket.recv_multipart(copy=True)
        if len(frames) != 1:
            reply = self._error("bad-request", f"a request is one frame, got {len(frames)}")
        else:
            reply = self.handle(frames[0])
        self.socket.send(reply)
        return True

    def serve(self, stop: threading.Event, *, poll_timeout_s: float = 0.1) -> None:
        """Answer requests until ``stop`` is set (checked every ``poll_timeout_s``)."""
        while not stop.is_set():
            self.serve_once(timeout_s=poll_timeout_s)


class Daemon(Protocol):
    """What :func:`attach` needs from the runtime."""

    def status(self) -> messages.Status: ...

    def description(self) -> messages.Description: ...

    def calibrate_subject(self, frames: int | None = None, path: str | None = None) -> Any:
        """Capture ``frames`` static frame sets, label them, calibrate and store the subject; return a summary."""

    def load_subject(self, path: str) -> Any: ...

    def load_calibration(self, path: str) -> Any: ...

    def calibrate_wand(self, args: dict[str, Any]) -> Any:
        """Start a live wand calibration (return at once: its progress and outcome are published)."""

    def record_start(self, name: str | None = None) -> Any: ...

    def record_stop(self) -> Any: ...

    def shutdown(self) -> None:
        """Begin stopping, as on SIGTERM (return at once: the reply goes out first)."""


def attach(server: ControlServer, daemon: Daemon) -> None:
    """Register every command against ``daemon``."""
    server.register("status", lambda args: messages.status_body(daemon.status(), t_publish_ns=time.monotonic_ns()))
    server.register("description", lambda args: messages.description_body(daemon.description()))
    server.register("calibrate-subject", lambda args: daemon.calibrate_subject(**args))
    server.register("load-subject", lambda args: daemon.load_subject(**args))
    server.register("load-calibration", lambda args: daemon.load_calibration(**args))
    server.register("calibrate-wand", lambda args: daemon.calibrate_wand(args))
    server.register("record-start", lambda args: daemon.record_start(**args))
    server.register("record-stop", lambda args: daemon.record_stop())

    def shutdown(args: dict[str, Any]) -> dict[str, bool]:
        daemon.shutdown()
        return {"stopping": True}

    server.register("shutdown", shutdown)
