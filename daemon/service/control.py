"""The control server: a ZeroMQ ROUTER socket that answers every request (docs/protocol.md, "Control socket").

Commands are dispatched by name to handlers the runtime registers (:meth:`ControlServer.register`), each taking
the request's ``args`` (already checked against the command's :class:`~mocapd.daemon.wire.commands.Command` spec, of
the table in :mod:`mocapd.daemon.wire.commands`, which clients share) and returning a JSON value.
A command that acts on the daemon (:attr:`Command.act`) runs only for a request that carries the server's token
(:mod:`.token_file`); one without it, or with another, gets ``unauthorized`` and nothing runs.
Every documented command exists from the start and answers ``not-available`` until a handler is registered;
:func:`attach` registers them all against a :class:`Daemon` (the runtime).

Nothing a client sends stops the server or leaves a request unanswered: malformed JSON, unknown commands, wrong
argument types, arguments out of their limits (:class:`~mocapd.daemon.wire.commands.Arg`, checked before any
handler runs), JSON nested too deep, oversized requests and envelopes without their empty delimiter frame get error
replies; a handler that raises a :class:`~mocapd.daemon.core.errors.MocapError` gets a ``failed`` reply, and any
other exception an ``internal`` one (with its traceback in the log). A frame beyond :data:`MAX_FRAME_BYTES` (or
16 × ``control.max_request_bytes``) is cut off by ZeroMQ itself, which drops that connection instead of reading it:
there is no one left to answer.
"""

from __future__ import annotations

import hmac
import logging
import os
import stat
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

import zmq

from mocapd.daemon.core.config import ControlConfig
from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS, Command
from mocapd.daemon.wire.messages import RequestError

from .sockets import BoundSocket

log = logging.getLogger(__name__)

Handler = Callable[[dict[str, Any]], Any]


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


MAX_FILE_BYTES = 16 << 20
"""A file a control command reads (a subject, a calibration) is at most this long: both are a few kB."""


def readable_file(path: str, *, what: str, max_bytes: int = MAX_FILE_BYTES) -> str:
    """``path``, once it is known to be a ``what`` (``subject file``...) that a control command may read: a regular
    file of at most ``max_bytes``. CommandError ``failed`` naming the file otherwise. It is opened without blocking
    (``O_NONBLOCK``), so that a named pipe, a device or a socket is refused at once instead of holding the control
    thread until something writes to it, and a huge file is refused before anything reads it. The daemon then reads
    the file by its path: one swapped for a pipe in between (by someone who may write in its folder) is not caught."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except OSError as e:
        raise CommandError("failed", f"{path}: cannot open the {what}: {e.strerror}") from e
    except ValueError as e:  # a NUL, or a lone surrogate that names no file
        raise CommandError("failed", f"{path!r}: not a file name: {e}") from e
    try:
        info = os.fstat(fd)
    finally:
        os.close(fd)
    if not stat.S_ISREG(info.st_mode):
        kind = (
            "a folder"
            if stat.S_ISDIR(info.st_mode)
            else "a named pipe"
            if stat.S_ISFIFO(info.st_mode)
            else "a socket"
            if stat.S_ISSOCK(info.st_mode)
            else "a device"
        )
        raise CommandError("failed", f"{path}: the {what} is {kind}, not a regular file")
    if info.st_size > max_bytes:
        raise CommandError("failed", f"{path}: the {what} is {info.st_size} bytes, more than {max_bytes}")
    return path


def new_path(
    command: str, name: str, path: str, *, within: Path, setting: str, overwrite: bool, folder: bool = False
) -> str:
    """Where the command may write for ``path`` (the argument ``name`` of ``command``): ``path`` taken inside the
    folder ``within`` (the setting ``setting``) when relative, once it is known to have no ``..`` in it, a folder
    that exists (nothing is created above it) and resolves (symbolic links followed) inside ``within``, and nothing
    there yet, unless ``overwrite``; then what is there must be a regular file (with ``folder``: a folder), not a
    symbolic link. RequestError ``bad-args`` otherwise. The daemon then writes by the path: a folder swapped for a
    symbolic link in between (by someone who may write in ``within``) is not caught."""
    where = within / path  # an absolute path stays as it is
    problem = None
    if ".." in Path(path).parts:
        problem = f"{path} goes up a folder ('..'): give it without"
    elif not where.parent.is_dir():
        problem = f"the folder {where.parent} does not exist"
    elif not where.parent.resolve().is_relative_to(within.resolve()):
        problem = f"{path} is outside {within.resolve()} ({setting}), the folder it may write in"
    elif os.path.lexists(where):
        kind = "folder" if folder else "regular file"
        if not overwrite:
            problem = f"{path} exists: give overwrite: true to replace it"
        elif where.is_symlink() or not (where.is_dir() if folder else where.is_file()):
            problem = f"{path} is not a {kind} (a symbolic link, or something else), so it is not replaced"
    if problem:
        raise RequestError("bad-args", f"{command}: {name}: {problem}")
    return str(where)


MAX_FRAME_BYTES = 64 << 20
"""ZeroMQ drops a connection that sends a frame longer than this (or 16 × ``control.max_request_bytes``, if more)
without reading it, so that no peer makes the daemon hold more; up to it, a request too long gets ``too-large``."""


class ControlServer(BoundSocket):
    """The control socket (a ROUTER, so that a request in a broken envelope is answered too) and its handlers
    (:class:`~mocapd.daemon.service.sockets.BoundSocket`: ``context``, ``close()``, ``with``). Serve it from one thread:
    :meth:`serve` until an event is set, or :meth:`serve_once`. :attr:`token` is a fresh one, which act commands
    need; whoever starts the server publishes it in :attr:`token_file` (``control.token_file``: ``mocapd run`` and
    ``replay`` do, :func:`~mocapd.daemon.cli.run.serve`)."""

    def __init__(self, settings: ControlConfig = ControlConfig(), *, context: zmq.Context | None = None):
        super().__init__(
            zmq.ROUTER,
            settings,
            section="control",
            context=context,
            options={zmq.MAXMSGSIZE: max(16 * settings.max_request_bytes, MAX_FRAME_BYTES)},
        )
        self.max_request_bytes = settings.max_request_bytes
        self._handlers: dict[str, Handler] = {name: not_available(name) for name in COMMANDS}
        self.token = token_file.new_token()
        self.token_file = token_file.configured(settings.token_file)
        self.requests = 0
        self.errors = 0
        """Requests answered with an error."""
        self.unauthorized = 0
        """Requests of act commands refused for want of the token (among :attr:`errors`)."""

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
                raise RequestError(
                    "unknown-command", f"unknown command {request.cmd[:40]!r} (commands: {', '.join(COMMANDS)})"
                )
            if command.act:
                self._authorise(command, request.token)
            result = self._handlers[command.name](command.check(request.args))
            return messages.reply_ok(result)
        except RequestError as e:
            return self._error(e.code, str(e))
        except CommandError as e:
            return self._error(e.code, str(e))
        except MocapError as e:
            return self._error("failed", str(e))
        except Exception as e:  # a bug in a handler: answer, log, and stay up
            log.exception("control: %s failed", body[:80])
            return self._error("internal", f"internal error: {type(e).__name__}: {e}")

    def _authorise(self, command: Command, token: str | None) -> None:
        """RequestError ``unauthorized`` unless ``token`` is the server's (compared in constant time)."""
        if token is not None and hmac.compare_digest(token.encode("utf-8", "surrogatepass"), self.token.encode()):
            return
        self.unauthorized += 1
        given = "has no token" if token is None else "has another token than the daemon's"
        raise RequestError(
            "unauthorized",
            f"{command.name} acts on the daemon and needs its token: the request "
            f'{given}; send "token": the contents of {self.token_file} (mocapctl '
            "reads it)",
        )

    def _error(self, code: str, message: str) -> bytes:
        self.errors += 1
        # A request's string may hold a lone surrogate (JSON's "\udbff"), which UTF-8 cannot carry back.
        message = message.encode("utf-8", "backslashreplace").decode("utf-8")
        log.debug("control: %s: %s", code, message)
        return messages.reply_error(code, message)

    def stages(self) -> dict[str, dict[str, int]]:
        """``status``'s ``control`` stage."""
        return {
            "control": {
                "dropped": 0,
                "requests": self.requests,
                "errors": self.errors,
                "unauthorized": self.unauthorized,
            }
        }

    def serve_once(self, *, timeout_s: float) -> bool:
        """Answer one request if one comes within ``timeout_s``; False when none came.

        A REQ peer's message is ``[empty, request]`` (a DEALER's should be the same): the reply goes back in the
        same envelope, the frames up to and including the first empty one. A message with no empty frame (a DEALER
        that left the delimiter out) is answered with ``bad-request`` as one frame, which is what such a peer
        reads; one with other than one frame after the delimiter, with one ``bad-request``. ROUTER never blocks on
        a peer: a reply to one that is gone, or that does not read its replies, is dropped."""
        if not self.socket.poll(int(timeout_s * 1000)):
            return False
        peer, *frames = self.socket.recv_multipart(copy=True)
        if b"" not in frames:
            self.requests += 1
            envelope, reply = (
                [],
                self._error(
                    "bad-request",
                    "the request has no empty delimiter frame before it "
                    "(a DEALER sends an empty frame, then the request)",
                ),
            )
        else:
            split = frames.index(b"") + 1
            envelope, body = frames[:split], frames[split:]
            if len(body) != 1:
                self.requests += 1
                reply = self._error("bad-request", f"a request is one frame, got {len(body)}")
            else:
                reply = self.handle(body[0])
        self.socket.send_multipart([peer, *envelope, reply])
        return True

    def serve(self, stop: threading.Event, *, poll_timeout_s: float = 0.1) -> None:
        """Answer requests until ``stop`` is set (checked every ``poll_timeout_s``)."""
        while not stop.is_set():
            self.serve_once(timeout_s=poll_timeout_s)


class Daemon(Protocol):
    """What :func:`attach` needs from the runtime."""

    def status(self) -> messages.Status: ...

    def description(self) -> messages.Description: ...

    def calibrate_subject(
        self, frames: int | None = None, path: str | None = None, job_timeout_s: float | None = None
    ) -> Any:
        """Start the job of capturing ``frames`` static frame sets, labelling them, calibrating and storing the
        subject; return ``{"job": ...}`` at once."""

    def load_subject(self, path: str, job_timeout_s: float | None = None) -> Any:
        """Start the job of loading a subject file; return ``{"job": ...}`` at once."""

    def load_calibration(self, path: str, job_timeout_s: float | None = None) -> Any:
        """Start the job of loading a calibration file; return ``{"job": ...}`` at once."""

    def calibrate_wand(self, args: dict[str, Any], job_timeout_s: float | None = None) -> Any:
        """Start the job of a live wand calibration; return ``{"job": ...}`` and the run at once (its progress and
        outcome are published too)."""

    def job(self, job_id: int) -> Any:
        """``{"job": ...}``: job ``job_id`` as it is now."""

    def cancel(self, job_id: int) -> Any:
        """Cancel job ``job_id``, releasing what it holds; ``{"job": ...}`` as it ended."""

    def record_start(self, name: str | None = None) -> Any: ...

    subjects_folder: Path
    """The folder ``calibrate-subject`` may write in (``model.subjects``)."""
    calibrations_folder: Path
    """The folder ``calibrate-wand`` may write in (``capture.calibrations``)."""

    def record_stop(self) -> Any: ...

    def event(self, label: str, t_ns: int | None = None, source: str | None = None) -> Any:
        """Publish the event marker ``label`` (at ``t_ns``, default now) and keep it with the session being
        recorded; return ``{"t_ns": ..., "recorded": ...}``."""

    def shutdown(self) -> None:
        """Begin stopping, as on SIGTERM (return at once: the reply goes out first)."""


def attach(server: ControlServer, daemon: Daemon) -> None:
    """Register every command against ``daemon``."""
    server.register("status", lambda args: messages.status_body(daemon.status(), t_publish_ns=time.monotonic_ns()))
    server.register("description", lambda args: messages.description_body(daemon.description()))

    def calibrate_subject(args: dict[str, Any]) -> Any:
        args = dict(args)
        overwrite = args.pop("overwrite", False)
        if "path" in args:  # the configured model.subject is the daemon's own to replace
            args["path"] = new_path(
                "calibrate-subject",
                "path",
                args["path"],
                within=daemon.subjects_folder,
                setting="model.subjects",
                overwrite=overwrite,
            )
        return daemon.calibrate_subject(**args)

    def calibrate_wand(args: dict[str, Any]) -> Any:
        args = dict(args)
        overwrite, timeout_s = args.pop("overwrite", False), args.pop("job_timeout_s", None)
        for name, folder in (("output", False), ("report", True)):
            if name in args:
                args[name] = new_path(
                    "calibrate-wand",
                    name,
                    args[name],
                    within=daemon.calibrations_folder,
                    setting="capture.calibrations",
                    overwrite=overwrite,
                    folder=folder,
                )
        return daemon.calibrate_wand(args, job_timeout_s=timeout_s)

    server.register("calibrate-subject", calibrate_subject)
    server.register(
        "load-subject",
        lambda args: daemon.load_subject(
            readable_file(args["path"], what="subject file"), job_timeout_s=args.get("job_timeout_s")
        ),
    )
    server.register(
        "load-calibration",
        lambda args: daemon.load_calibration(
            readable_file(args["path"], what="calibration file"), job_timeout_s=args.get("job_timeout_s")
        ),
    )
    server.register("calibrate-wand", calibrate_wand)
    server.register("job", lambda args: daemon.job(args["id"]))
    server.register("cancel", lambda args: daemon.cancel(args["id"]))
    server.register("record-start", lambda args: daemon.record_start(**args))
    server.register("record-stop", lambda args: daemon.record_stop())
    server.register("event", lambda args: daemon.event(**args))

    def shutdown(args: dict[str, Any]) -> dict[str, bool]:
        daemon.shutdown()
        return {"stopping": True}

    server.register("shutdown", shutdown)
