"""The control socket's client: :class:`Control`, one method per command of the protocol
(:data:`mocapd.daemon.wire.commands.COMMANDS`; docs/protocol.md, "Commands"), and where the control token is."""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zmq

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS

from . import typed
from .subscriber import NoAnswer, socket

DEFAULT_CONTROL = "tcp://127.0.0.1:5571"
"""The daemon's control endpoint unless its ``control.endpoint`` says otherwise."""
TOKEN_FILE_ENV = "MOCAPD_TOKEN_FILE"
"""The environment variable that names the token file (:func:`token_paths`)."""
JOB_POLL_S = 0.2
""":meth:`Control.wait_job` asks the daemon for the job this often."""

Job = dict[str, Any]
"""A job object (docs/schema/job.json): ``id``, ``kind``, ``state`` (``running``, ``done``, ``failed``,
``cancelled``), ``args``, times, and once over its ``result`` or ``error`` (``code``, ``message``)."""


class Refused(MocapError):
    """The daemon answered ``command`` with an error: :attr:`code` (one of
    :data:`~mocapd.daemon.wire.messages.ERROR_CODES`: ``unauthorized``, ``bad-args``, ``failed``...) and its
    :attr:`message`; for ``unauthorized``, :attr:`token_file` is where the token sent came from."""

    def __init__(self, command: str, code: str, message: str, token_file: Path | None = None):
        sent = f" (sent the token of {token_file})" if token_file is not None else ""
        super().__init__(f"{code}: {message}{sent}")
        self.command, self.code, self.message, self.token_file = command, code, message, token_file


class JobFailed(MocapError):
    """A job ended other than ``done``: :attr:`job` as it ended (its ``state`` and ``error``)."""

    def __init__(self, job: Job):
        error = job.get("error") or {}
        super().__init__(f"job {job['id']} {job['state']}: {error.get('code')}: {error.get('message')}")
        self.job = job


def token_paths(
    given: str | Path | None = None, configured: str | None = None, environ: Mapping[str, str] = os.environ
) -> tuple[Path, ...]:
    """Where to look for the control token, first to last: ``given``, else ``configured`` (the daemon's
    ``control.token_file``), else ``$MOCAPD_TOKEN_FILE``, else the defaults (the daemon's default in this
    environment, a daemon run by hand by the same user, then the systemd service's ``/run/mocapd/control.token``)."""
    chosen = given or configured or environ.get(TOKEN_FILE_ENV)
    return (Path(chosen),) if chosen else token_file.default_paths(environ)


class Control:
    """Requests to the daemon's control ``endpoint``, each on a REQ socket of its own that waits ``timeout_s`` for
    the reply (else :class:`NoAnswer`), CURVE when ``server_key`` is given (with ``client_keys``). The commands
    that act on the daemon send its control token, read from the first of ``token_files`` that exists
    (:func:`token_paths` by default). Every command method returns the reply's result (a JSON value; typed for
    :meth:`status` and :meth:`description`) or raises :class:`Refused`; the job commands answer at once with
    ``{"job": {...}}``, and :meth:`wait_job` waits for the job to end. Close it, or use it as a context manager."""

    def __init__(
        self,
        endpoint: str = DEFAULT_CONTROL,
        *,
        timeout_s: float = 5.0,
        token_files: tuple[Path, ...] | None = None,
        server_key: bytes | None = None,
        client_keys: tuple[bytes, bytes] | None = None,
        context: zmq.Context | None = None,
    ):
        self.endpoint, self.timeout_s = endpoint, timeout_s
        self.token_files = token_files if token_files is not None else token_paths()
        self._keys = (server_key, client_keys)
        self._own_context = context is None
        self._ctx = zmq.Context() if context is None else context

    @property
    def token_file(self) -> Path:
        """The first of :attr:`token_files` that exists (else the first)."""
        return next((p for p in self.token_files if p.exists()), self.token_files[0])

    def token(self, cmd: str) -> str:
        """The control token, which ``cmd`` needs; MocapError naming where it was looked for when it cannot be
        read."""
        try:
            return token_file.read(self.token_file)
        except MocapError as e:
            tried = f" (looked for {', '.join(map(str, self.token_files))})" if len(self.token_files) > 1 else ""
            raise MocapError(
                f"{cmd} needs the daemon's control token: {e}{tried}; is mocapd running, and may you read it (the "
                f"mocapd group)? Or name the token file (mocapctl --token-file, ${TOKEN_FILE_ENV})"
            ) from e

    def request(self, cmd: str, args: Mapping[str, Any] | None = None) -> messages.Reply:
        """Send one request (with the token, for a command that acts) and return the reply, ok or not; NoAnswer
        after :attr:`timeout_s`, ProtocolError when the reply is malformed, MocapError for a command that is not one
        of the protocol's or an endpoint that is not one."""
        if cmd not in COMMANDS:
            raise MocapError(f"unknown command {cmd!r} (commands: {', '.join(COMMANDS)})")
        token = self.token(cmd) if COMMANDS[cmd].act else None
        with socket(self._ctx, zmq.REQ, *self._keys) as s:
            try:
                s.connect(self.endpoint)
            except zmq.ZMQError as e:
                raise MocapError(f"cannot connect to {self.endpoint!r}: {e}") from e
            s.send(messages.request(cmd, dict(args or {}), token=token))
            if not s.poll(int(self.timeout_s * 1000)):
                raise NoAnswer(f"no reply from {self.endpoint} within {self.timeout_s} s (is mocapd running?)")
            return messages.parse_reply(s.recv())

    def call(self, cmd: str, args: Mapping[str, Any] | None = None) -> Any:
        """The result of command ``cmd`` with ``args`` (those that are None left out); :class:`Refused` when the
        daemon answers with an error."""
        reply = self.request(cmd, {k: v for k, v in (args or {}).items() if v is not None})
        if not reply.ok:
            sent = self.token_file if reply.code == "unauthorized" else None
            raise Refused(cmd, reply.code, reply.message, sent)
        return reply.result

    # --- one method per command (docs/protocol.md, "Commands") ---

    def status(self) -> typed.Status:
        """The daemon's status, as the ``status`` topic publishes it."""
        return typed.status(self.call("status"))

    def description(self) -> typed.Description:
        """The segment, joint, marker and camera names, as the ``description`` topic publishes them."""
        return typed.description(self.call("description"))

    def calibrate_subject(
        self,
        *,
        frames: int | None = None,
        path: str | None = None,
        overwrite: bool | None = None,
        job_timeout_s: float | None = None,
    ) -> dict[str, Job]:
        """Start capturing ``frames`` static frames and calibrating the subject from them (stored in ``path``):
        ``{"job": ...}``."""
        args = {"frames": frames, "path": path, "overwrite": overwrite, "job_timeout_s": job_timeout_s}
        return self.call("calibrate-subject", args)

    def load_subject(self, path: str, *, job_timeout_s: float | None = None) -> dict[str, Job]:
        """Start loading the subject file ``path`` (the daemon's path): ``{"job": ...}``."""
        return self.call("load-subject", {"path": str(path), "job_timeout_s": job_timeout_s})

    def load_calibration(self, path: str, *, job_timeout_s: float | None = None) -> dict[str, Job]:
        """Start loading the camera calibration file ``path`` (the daemon's path): ``{"job": ...}``."""
        return self.call("load-calibration", {"path": str(path), "job_timeout_s": job_timeout_s})

    def calibrate_wand(self, seconds: float, **options: Any) -> dict[str, Any]:
        """Start a live wand calibration capturing for ``seconds``, with the command's other arguments as keywords
        (``output``, ``report``, ``wand_mm``, ``lframe_mm``, ``refine``, ``warn_px``, ``overwrite``,
        ``job_timeout_s``): ``{"run": ..., "seconds": ..., "job": ...}``; its progress is on the ``calibration``
        topic."""
        return self.call("calibrate-wand", {"seconds": seconds, **options})

    def job(self, id: int) -> dict[str, Job]:
        """``{"job": ...}``: the job ``id`` as it is now."""
        return self.call("job", {"id": id})

    def cancel(self, id: int) -> dict[str, Job]:
        """Cancel the running job ``id``: ``{"job": ...}`` (cancelled)."""
        return self.call("cancel", {"id": id})

    def record_start(self, name: str | None = None) -> dict[str, Any]:
        """Start recording a session (named by the date and time unless ``name`` is given): ``{"directory": ...}``."""
        return self.call("record-start", {"name": name})

    def record_stop(self) -> Any:
        """Stop recording."""
        return self.call("record-stop")

    def event(self, label: str, *, t_ns: int | None = None, source: str | None = None) -> dict[str, Any]:
        """Mark an event ``label`` at ``t_ns`` (the daemon's clock, CLOCK_MONOTONIC ns; default: when the daemon
        gets it), from ``source``: ``{"t_ns": ..., "recorded": ...}`` (whether a session being recorded keeps it)."""
        return self.call("event", {"label": label, "t_ns": t_ns, "source": source})

    def shutdown(self) -> Any:
        """Stop the daemon."""
        return self.call("shutdown")

    def wait_job(self, job: Job, *, poll_s: float = JOB_POLL_S, timeout_s: float | None = None) -> Job:
        """Wait for ``job`` (a job object, as a command answered it) to end, asking for it every ``poll_s``; the
        job as it ended ``done`` (its ``result`` has the outcome). :class:`JobFailed` when it ended otherwise,
        NoAnswer when it is still running after ``timeout_s`` (None: no limit; the job goes on in the daemon)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while job["state"] == "running":
            if deadline is not None and time.monotonic() > deadline:
                raise NoAnswer(f"job {job['id']} still running after {timeout_s} s (it goes on in the daemon)")
            time.sleep(poll_s)
            job = self.job(job["id"])["job"]
        if job["state"] != "done":
            raise JobFailed(job)
        return job

    def close(self) -> None:
        if self._own_context:
            self._ctx.destroy(linger=0)

    def __enter__(self) -> Control:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
