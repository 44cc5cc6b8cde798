"""The publishing socket's client: :class:`Subscriber` yields typed messages (:mod:`.typed`) and counts the frames
it missed (:class:`FrameGaps`)."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import zmq
import zmq.auth

from mocapd.daemon.core.errors import MocapError
from mocapd.daemon.wire import messages

from . import typed

DEFAULT_PUBLISH = "tcp://127.0.0.1:5570"
"""The daemon's publishing endpoint unless its ``publish.endpoint`` says otherwise."""


class NoAnswer(MocapError):
    """The daemon did not answer (a reply, or a message) in time."""


def curve_keys(server_key_file: str | Path, client_key_file: str | Path) -> tuple[bytes, tuple[bytes, bytes]]:
    """``(server_key, (public, secret))`` for a daemon that uses CURVE: the server's public key from its
    certificate file, this client's key pair from its secret certificate file (``*.key_secret``); MocapError
    naming the file when one cannot be read or holds no secret key."""
    try:
        server_key, _ = zmq.auth.load_certificate(server_key_file)
        public, secret = zmq.auth.load_certificate(client_key_file)
    except (OSError, ValueError) as e:
        raise MocapError(f"cannot read a CURVE key: {e}") from e
    if secret is None:
        raise MocapError(f"{client_key_file} holds no secret key (the *.key_secret file is needed)")
    return server_key, (public, secret)


def socket(
    ctx: zmq.Context, kind: int, server_key: bytes | None = None, client_keys: tuple[bytes, bytes] | None = None
) -> zmq.Socket:
    """A socket of ``kind`` that does not linger, a CURVE client of ``server_key`` when it is given (with the
    ``client_keys`` ``(public, secret)``)."""
    s = ctx.socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    if server_key is not None:
        if client_keys is None:
            s.close()
            raise MocapError("a CURVE server key needs this client's keys too")
        s.curve_serverkey = server_key
        s.curve_publickey, s.curve_secretkey = client_keys
    return s


@dataclasses.dataclass
class FrameGaps:
    """The frame numbers of one topic (``pose`` or ``markers``) as this subscriber received them. The daemon numbers
    its frame sets from 0 without a gap, so a number further on than the next means the ones between never arrived
    here: dropped in the daemon (its ``processing`` stage's ``dropped`` and ``errors``, which it counts) or by
    ZeroMQ for this subscriber alone, when it fell ``publish.send_hwm`` messages behind (which only the subscriber
    can count: the daemon's ``publish.dropped`` does not see it, docs/protocol.md). A lower number is a new run of
    the daemon (counted in ``restarts``; not a gap)."""

    received: int = 0
    missed: int = 0
    """Frames never received between two that were."""
    gaps: int = 0
    """Runs of missed frames."""
    restarts: int = 0
    last: int | None = None

    def see(self, frame: int) -> int:
        """Count ``frame``; the frames missed just before it (0 when none)."""
        missed = frame - self.last - 1 if self.last is not None and frame > self.last + 1 else 0
        if self.last is not None and frame <= self.last:
            self.restarts += 1
        self.received += 1
        self.missed += missed
        self.gaps += missed > 0
        self.last = frame
        return missed

    def summary(self) -> dict[str, int]:
        return {"received": self.received, "missed": self.missed, "gaps": self.gaps, "restarts": self.restarts}

    def line(self, topic: str) -> str:
        return f"{topic}: {self.received} received here, {self.missed} missed in {self.gaps} gaps" + (
            f", {self.restarts} restarts of the frame numbers" if self.restarts else ""
        )


class Subscriber:
    """A SUB socket connected to the daemon's publishing ``endpoint``, subscribed to ``topics`` (names among
    ``pose``, ``markers``, ``status``, ``description``, ``calibration``), CURVE when ``server_key`` is given (with
    ``client_keys``, :func:`curve_keys`). Iterating yields the typed messages (:data:`~.typed.Message`) as they
    come, each stamped with ``t_receive_ns``; when ``timeout_s`` is not None, iteration raises :class:`NoAnswer`
    once nothing has come for that long. A message that is malformed or of another major version raises
    ProtocolError. :attr:`gaps` counts, per topic of frame sets (``pose``, ``markers``), the frames missed here.
    Close it (:meth:`close`, or use it as a context manager); its own ZeroMQ context unless ``context`` is given."""

    def __init__(
        self,
        endpoint: str = DEFAULT_PUBLISH,
        topics: Iterable[str] = ("pose",),
        *,
        timeout_s: float | None = None,
        server_key: bytes | None = None,
        client_keys: tuple[bytes, bytes] | None = None,
        context: zmq.Context | None = None,
        rcvhwm: int | None = None,
    ):
        self.endpoint = endpoint
        self.topics = tuple(topics)
        unknown = [t for t in self.topics if t.encode() not in messages.TOPICS]
        if unknown:
            known = ", ".join(t.decode() for t in messages.TOPICS)
            raise MocapError(f"unknown topic {unknown[0]!r} (topics: {known})")
        self.timeout_s = timeout_s
        self.gaps = {t: FrameGaps() for t in self.topics if t in ("pose", "markers")}
        self._own_context = context is None
        self._ctx = zmq.Context() if context is None else context
        self._socket = socket(self._ctx, zmq.SUB, server_key, client_keys)
        try:
            if rcvhwm is not None:
                self._socket.setsockopt(zmq.RCVHWM, rcvhwm)
            for topic in self.topics:
                self._socket.setsockopt(zmq.SUBSCRIBE, topic.encode())
            self._socket.connect(endpoint)
        except zmq.ZMQError as e:
            self.close()
            raise MocapError(f"cannot connect to {endpoint!r}: {e}") from e

    def receive(self, timeout_s: float | None = None) -> typed.Message | None:
        """The next message, waiting ``timeout_s`` at most (None: as long as it takes); None when none came."""
        if timeout_s is not None and not self._socket.poll(max(0, int(timeout_s * 1000))):
            return None
        frames = self._socket.recv_multipart()
        message = typed.parse(frames, time.monotonic_ns())
        gaps = self.gaps.get(frames[0].decode())
        if gaps is not None:
            gaps.see(message.frame)
        return message

    def fileno(self) -> int:
        """The socket's file descriptor, for an event loop's ``add_reader``: it becomes readable when messages may
        have come, and stays quiet until :meth:`receive` has taken every message waiting (ZeroMQ signals edges)."""
        return self._socket.getsockopt(zmq.FD)

    def attach(
        self,
        loop: asyncio.AbstractEventLoop,
        on_message: Callable[[typed.Message], object],
        on_error: Callable[[MocapError], object],
    ) -> None:
        """Read in ``loop`` (running in this thread) until :meth:`detach`: ``on_message`` with each message as it
        comes, ``on_error`` with the error of each that cannot be read (the next is read then)."""
        loop.add_reader(self.fileno(), self._drain, on_message, on_error)
        loop.call_soon(self._drain, on_message, on_error)  # what came before the reader was added signals no edge

    def detach(self, loop: asyncio.AbstractEventLoop) -> None:
        """Stop reading in ``loop`` (:meth:`attach`)."""
        loop.remove_reader(self.fileno())

    def _drain(self, on_message: Callable[[typed.Message], object], on_error: Callable[[MocapError], object]) -> None:
        """Every message waiting (ZeroMQ signals its socket once for all of them)."""
        while True:
            try:
                message = self.receive(0)
            except MocapError as e:
                on_error(e)
                continue
            if message is None:
                return
            on_message(message)

    def __iter__(self) -> Iterator[typed.Message]:
        while True:
            message = self.receive(self.timeout_s)
            if message is None:
                raise NoAnswer(f"nothing published on {self.endpoint} within {self.timeout_s} s (is mocapd running?)")
            yield message

    def close(self) -> None:
        self._socket.close(linger=0)
        if self._own_context and not self._ctx.closed:
            self._ctx.term()

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
