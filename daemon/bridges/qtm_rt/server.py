"""The QTM RT server: an asyncio TCP server (one :class:`Session` per client) and one UDP socket for the clients
that stream over UDP, fed each frame by :meth:`Server.on_frame` in the event loop's thread.

A session answers each command packet with the protocol's own reply (a command, XML, data, event or error
packet). Bad input never ends the server: an unknown or unsupported command gets an error packet naming it and
the session goes on; a packet whose header cannot be a packet (its size out of bounds, its type unknown: the stream
can no longer be framed) gets an error packet and the session is closed. A client that does not read what it
streams, until more than ``send_buffer_bytes`` wait for it, is dropped; the others are not held back.
"""

from __future__ import annotations

import asyncio
import dataclasses
import ipaddress
import logging
import socket
import time
from collections.abc import Callable

from mocapd.daemon.client import Description, Status
from mocapd.daemon.core.errors import MocapError, ProtocolError

from ..feed import Frame, conform
from . import packets, parameters
from .packets import Component, Event, PacketType

log = logging.getLogger(__name__)

PROTOCOL_VERSIONS = (1, 1), (1, 99)
"""The protocol versions a client may set (the layouts of the components served did not change within 1.x)."""
DEFAULT_VERSION = (1, 1)
"""A client's version until it sets one, as QTM has it."""
STALE_S = 2.0
"""No frame from the daemon for this long: the clients get the ``ConnectionClosed`` event."""
CALIBRATION_JOBS = ("load-calibration", "calibrate-wand")
"""The daemon's jobs that change its calibration: once one is ``done``, the clients get ``CameraSettingsChanged``."""
UNSUPPORTED = (
    "takecontrol", "releasecontrol", "new", "close", "start", "stop", "load", "save", "loadproject", "trig",
    "setqtmevent", "event", "calibrate", "reprocess", "getcapturec3d", "getcaptureqtm", "getcapture", "led",
)  # fmt: skip
"""QTM's commands that control a measurement, which mocapd's bridge does not take (its control socket does)."""


@dataclasses.dataclass(frozen=True)
class Stream:
    """A client's ``StreamFrames``: the ``components``, every how many frames (``every``: frame numbers divisible
    by it) and, for UDP, the ``(address, port)`` to send to (None: over the session's TCP connection)."""

    components: tuple[Component, ...]
    every: int
    udp: tuple[str, int] | None


def parse_components(words: list[str]) -> tuple[Component, ...]:
    """The components named by ``words``; ProtocolError naming one mocapd has no data for, or not a component."""
    if not words:
        raise ProtocolError("no component given (mocapd serves " + ", ".join(packets.NAMES) + ")")
    out = []
    for w in words:
        c = packets.NAMES.get(w.lower())
        if c is None:
            what = "mocapd has no" if w.lower() in packets.OTHER_COMPONENTS else "unknown component"
            raise ProtocolError(
                f"{what} {w!r} (mocapd serves 3D, 3DRes, 3DNoLabels, 3DNoLabelsRes, 6D, 6DRes, 6DEuler, 6DEulerRes)"
            )
        out.append(c)
    return tuple(dict.fromkeys(out))


def encode(frame: Frame, c: Component) -> bytes:
    """Component ``c`` of ``frame``."""
    if c == Component.MARKERS_3D:
        return packets.markers_3d(frame.markers_mm)
    if c == Component.MARKERS_3D_RES:
        return packets.markers_3d(frame.markers_mm, frame.marker_residual_mm)
    if c in (Component.MARKERS_3D_NO_LABELS, Component.MARKERS_3D_NO_LABELS_RES):
        residual = None if c == Component.MARKERS_3D_NO_LABELS else frame.unlabelled_residual_mm
        return packets.markers_no_labels(frame.unlabelled_mm, residual)
    euler = c in (Component.BODIES_6D_EULER, Component.BODIES_6D_EULER_RES)
    residual = frame.segment_residual_mm if c in (Component.BODIES_6D_RES, Component.BODIES_6D_EULER_RES) else None
    return packets.bodies_6d(frame.origin_mm, frame.R, residual, euler=euler)


class Server:
    """The QTM RT server of the frames given to :meth:`on_frame`, at ``rate_hz`` (the daemon's trigger rate, for
    ``General`` and ``Frequency:N``); at most ``max_clients`` at once; a client with more than
    ``send_buffer_bytes`` unread is dropped. :attr:`counters` counts clients and what was sent."""

    def __init__(self, *, rate_hz: float, max_clients: int, send_buffer_bytes: int, software: str):
        self.rate_hz = rate_hz
        self.max_clients = max_clients
        self.send_buffer_bytes = send_buffer_bytes
        self.software = software
        self.sessions: set[Session] = set()
        self.frame: Frame | None = None
        self.names: parameters.Names | None = None
        self.state = Event.CONNECTION_CLOSED
        self.counters = {
            "clients": 0,
            "refused": 0,
            "dropped_slow": 0,
            "bad_packets": 0,
            "frames": 0,
            "unnamed": 0,
            "packets": 0,
        }
        self._encoded: dict[tuple[Component, ...], bytes] = {}
        self._last_frame_s = 0.0
        self._udp: asyncio.DatagramTransport | None = None
        self._server: asyncio.Server | None = None
        self._watcher: asyncio.Task | None = None
        self._jobs_seen: set[int] | None = None

    async def start(self, host: str, port: int) -> tuple[str, int]:
        """Listen on ``host``:``port`` (0: a port the system chooses) for TCP, and open the UDP socket; the TCP
        address bound; MocapError naming the address when it cannot be listened on (taken, not this host's)."""
        try:
            self._server = await asyncio.start_server(self._accept, host, port)
        except OSError as e:
            raise MocapError(f"cannot listen on {host}:{port}: {e.strerror or e}") from e
        bound = self._server.sockets[0].getsockname()[:2]
        loop = asyncio.get_running_loop()
        self._udp, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=(host, 0))
        self._watcher = loop.create_task(self._watch())
        log.info("qtm-rt bound to %s:%d", *bound)
        return bound

    async def close(self) -> None:
        """``QTMShuttingDown`` to every client, then close them, the listening socket and the UDP socket."""
        if self._watcher is not None:
            self._watcher.cancel()
        self.broadcast(packets.event(Event.QTM_SHUTTING_DOWN))
        for s in list(self.sessions):
            s.close()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._udp is not None:
            self._udp.close()

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)
        if len(self.sessions) >= self.max_clients:
            self.counters["refused"] += 1
            writer.write(packets.error(f"too many clients: mocapd's QTM RT server takes {self.max_clients}"))
            writer.close()
            return
        self.counters["clients"] += 1
        session = Session(self, reader, writer)
        self.sessions.add(session)
        try:
            await session.run()
        finally:
            self.sessions.discard(session)

    # --- the daemon's side ---------------------------------------------------------------------------------------

    def on_description(self, d: Description) -> None:
        """The names the parameters give (the labelled markers, the segments with their sides, for their colours),
        in the order of the frames' components; ``CameraSettingsChanged`` to every client when they change."""
        names = parameters.Names(
            d.markers, tuple(s.name for s in d.segments), {s.name: s.side for s in d.segments}, self.rate_hz
        )
        if names != self.names:
            log.info("description: %d markers, %d segments", len(names.markers), len(names.segments))
            if self.names is not None:
                self.broadcast(packets.event(Event.CAMERA_SETTINGS_CHANGED))
            self.names = names

    def on_status(self, status: Status) -> None:
        """``CameraSettingsChanged`` to every client when a job that changes the calibration (a calibration loaded,
        a wand calibration solved and loaded) is ``done``; those over before this server's first status are not."""
        done = {j["id"] for j in status.raw.get("jobs", ()) if j["kind"] in CALIBRATION_JOBS and j["state"] == "done"}
        if self._jobs_seen is not None and done - self._jobs_seen:
            log.info("event CAMERA_SETTINGS_CHANGED (calibration changed)")
            self.broadcast(packets.event(Event.CAMERA_SETTINGS_CHANGED))
        self._jobs_seen = done | (self._jobs_seen or set())

    def on_frame(self, frame: Frame) -> None:
        """A frame from the daemon: events for what changed (the run, recording, replay), then the frame to every
        client streaming it, in the names of the description (:func:`~mocapd.daemon.bridges.feed.conform`). A frame
        with a name the description has not (the daemon's names changed, and its new description has not come yet)
        is skipped and counted (``unnamed``): the parameters would not fit it."""
        names = self.names
        frame = None if names is None else conform(frame, names.markers, names.segments, frame.joint_names)
        if frame is None:
            self.counters["unnamed"] += 1
            return
        previous, self.frame = self.frame, frame
        self._encoded = {}
        self._last_frame_s = time.monotonic()
        self.counters["frames"] += 1
        self._state_events(previous, frame)
        for session in list(self.sessions):
            stream = session.stream
            if stream is not None and frame.frame % stream.every == 0:
                session.send_data(self.data(stream.components), stream.udp)

    def _state_events(self, previous: Frame | None, frame: Frame) -> None:
        """The events of the step from ``previous`` to ``frame``: a new run of the daemon (its frame numbers start
        again, or it had gone quiet) is ``Connected``; a replay ``RTfromFileStarted`` and its end
        ``RTfromFileStopped``; recording ``CaptureStarted`` and ``CaptureStopped``."""
        events = []
        restarted = previous is None or frame.frame < previous.frame or self.state == Event.CONNECTION_CLOSED
        replay, was_replay = frame.mode == "replay", previous is not None and previous.mode == "replay"
        if was_replay and (not replay or restarted):
            events.append(Event.RT_FROM_FILE_STOPPED)
        if restarted or (was_replay and not replay):
            events.append(Event.CONNECTED)
        if replay and (restarted or not was_replay):
            events.append(Event.RT_FROM_FILE_STARTED)
        was_recording = previous is not None and previous.recording and not restarted
        if frame.recording and not was_recording:
            events.append(Event.CAPTURE_STARTED)
        elif was_recording and not frame.recording:
            events.append(Event.CAPTURE_STOPPED)
        for e in events:
            log.info("event %s (frame %d)", e.name, frame.frame)
            self.state = e
            self.broadcast(packets.event(e))

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(STALE_S / 4)
            if self.state != Event.CONNECTION_CLOSED and time.monotonic() - self._last_frame_s > STALE_S:
                log.warning("no frame from the daemon for %g s", STALE_S)
                self.state = Event.CONNECTION_CLOSED
                self.broadcast(packets.event(Event.CONNECTION_CLOSED))

    # --- the clients' side ---------------------------------------------------------------------------------------

    def data(self, components: tuple[Component, ...]) -> bytes:
        """The data packet of the latest frame with ``components`` (encoded once per frame for all clients); an
        error packet before the first frame (a client waiting for data would wait on ``NoMoreData``)."""
        if self.frame is None:
            return packets.error("no frame yet: the daemon has published none since this server started")
        out = self._encoded.get(components)
        if out is None:
            f = self.frame
            out = packets.data(f.t_trigger_ns // 1000, f.frame, [encode(f, c) for c in components])
            self._encoded[components] = out
        return out

    def broadcast(self, packet: bytes) -> None:
        for s in list(self.sessions):
            s.send(packet)

    def send_udp(self, packet: bytes, address: tuple[str, int]) -> None:
        if self._udp is not None:
            self._udp.sendto(packet, address)


def _version(words: list[str]) -> tuple[int, int]:
    try:
        major, minor = (int(x) for x in words[0].split("."))
    except (IndexError, ValueError):
        raise ProtocolError(f"Version needs MAJOR.MINOR, not {' '.join(words)!r}") from None
    if not PROTOCOL_VERSIONS[0] <= (major, minor) <= PROTOCOL_VERSIONS[1]:
        raise ProtocolError("Version NOT supported (mocapd speaks 1.1 and later 1.x)")
    return major, minor


class Session:
    """One client's connection: its protocol version, its stream, the commands it sends."""

    def __init__(self, server: Server, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.server, self.reader, self.writer = server, reader, writer
        self.peer = writer.get_extra_info("peername")[:2]
        self.version = DEFAULT_VERSION
        self.stream: Stream | None = None
        self._commands: dict[str, Callable[[list[str]], bytes | None]] = {
            "version": self._version,
            "qtmversion": lambda w: packets.command(f"QTM Version is {self.server.software}"),
            "byteorder": lambda w: packets.command("Byte order is little endian"),
            "getstate": lambda w: packets.event(self.server.state),
            "getlastevent": lambda w: packets.event(self.server.state),
            "getparameters": self._parameters,
            "getcurrentframe": lambda w: self.server.data(parse_components(w)),
            "streamframes": self._stream_frames,
        }

    async def run(self) -> None:
        log.info("client %s:%d connected", *self.peer)
        self.send(packets.command("QTM RT Interface connected"))
        try:
            while not self.writer.is_closing():
                size, kind = packets.parse_header(await self.reader.readexactly(packets.HEADER.size))
                reply = self.handle(kind, await self.reader.readexactly(size))
                if reply is not None:
                    self.send(reply)
        except ProtocolError as e:
            self.server.counters["bad_packets"] += 1
            log.warning("client %s:%d: %s: closing its connection", *self.peer, e)
            self.send(packets.error(str(e)))
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            log.info("client %s:%d gone", *self.peer)
            self.close()

    def handle(self, kind: int, body: bytes) -> bytes | None:
        """The reply to one packet (None: the command has none, as ``StreamFrames``); an error packet for a packet
        that is not a command, or a command refused."""
        if kind != PacketType.COMMAND:
            what = "settings (XML packets)" if kind == PacketType.XML else f"packets of type {kind}"
            return packets.error(f"mocapd's QTM RT server does not take {what}")
        try:
            words = packets.body_text(body).split()
            if not words:
                raise ProtocolError("empty command")
            name = words[0].lower()
            if name in UNSUPPORTED:
                raise ProtocolError(f"{words[0]}: not supported by mocapd (it streams; its control socket controls)")
            if name not in self._commands:
                raise ProtocolError(f"Parse error: unknown command {words[0]!r}")
            return self._commands[name](words[1:])
        except ProtocolError as e:
            self.server.counters["bad_packets"] += 1
            return packets.error(str(e))

    def _version(self, words: list[str]) -> bytes:
        if words:
            self.version = _version(words)
            return packets.command(f"Version set to {self.version[0]}.{self.version[1]}")
        return packets.command(f"Version is {self.version[0]}.{self.version[1]}")

    def _parameters(self, words: list[str]) -> bytes:
        asked = parameters.groups(words)
        names = self.server.names or parameters.Names((), (), {}, self.server.rate_hz)
        return packets.text(PacketType.XML, parameters.xml(names, asked, self.version))

    def _stream_frames(self, words: list[str]) -> None:
        if words and words[0].lower() == "stop":
            self.stream = None
            return None
        if not words:
            raise ProtocolError("StreamFrames needs Stop, AllFrames, Frequency:N or FrequencyDivisor:N")
        rate, _, n = words[0].lower().partition(":")
        every = 1
        if rate in ("frequency", "frequencydivisor"):
            try:
                value = int(n)
                if value < 1:
                    raise ValueError
            except ValueError:
                raise ProtocolError(f"{words[0]}: N must be a whole number from 1") from None
            every = value if rate == "frequencydivisor" else max(1, round(self.server.rate_hz / value))
        elif rate != "allframes":
            raise ProtocolError(f"{words[0]}: not AllFrames, Frequency:N nor FrequencyDivisor:N")
        udp = None
        rest = words[1:]
        if rest and rest[0].lower().startswith("udp"):
            udp = self._udp_target(rest.pop(0))
        self.stream = Stream(parse_components(rest), every, udp)
        log.info(
            "client %s:%d streams %s every %d frames%s",
            *self.peer,
            ", ".join(c.name for c in self.stream.components),
            every,
            f" over UDP to {udp}" if udp else "",
        )
        return None

    def _udp_target(self, word: str) -> tuple[str, int]:
        """``UDP:port`` or ``UDP:address:port``: where to stream; only to the client's own address."""
        parts = word.split(":")[1:]
        try:
            port = int(parts[-1])
            address = parts[0] if len(parts) == 2 else self.peer[0]
            if not 1 <= port <= 65535 or len(parts) > 2:
                raise ValueError
            same = ipaddress.ip_address(address) == ipaddress.ip_address(self.peer[0])
        except (ValueError, IndexError):
            raise ProtocolError(f"{word}: not UDP:port or UDP:address:port") from None
        if not same:
            raise ProtocolError(f"{word}: mocapd streams over UDP only to the client's own address {self.peer[0]}")
        return address, port

    def send(self, packet: bytes) -> None:
        """Write ``packet``; drop the client when more than the server's ``send_buffer_bytes`` wait unread."""
        transport = self.writer.transport
        if transport.is_closing():
            return
        self.writer.write(packet)
        self.server.counters["packets"] += 1
        if transport.get_write_buffer_size() > self.server.send_buffer_bytes:
            self.server.counters["dropped_slow"] += 1
            log.warning(
                "client %s:%d does not read what it streams (more than %d bytes wait): dropped",
                *self.peer,
                self.server.send_buffer_bytes,
            )
            transport.abort()

    def send_data(self, packet: bytes, udp: tuple[str, int] | None) -> None:
        if udp is None:
            self.send(packet)
        else:
            self.server.send_udp(packet, udp)

    def close(self) -> None:
        self.stream = None
        if not self.writer.is_closing():
            self.writer.close()
