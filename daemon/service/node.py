"""A camera node (``mocapd node``): its cameras' threads capture and detect as the daemon's do (:mod:`.capture`,
unchanged), and their centroids go to the central daemon over the node link (:mod:`.node_link`) instead of an
inbox; pixels never leave the node.

The camera threads hand their centroids to :meth:`NodeLink.offer`, a bounded queue (``central.queue`` frames; a full
one drops the new frame and counts it), and their comings and goings to :meth:`NodeLink.event`. The link's thread
owns the DEALER socket: it answers the central daemon's pings first (their times are the clock estimate's), then
sends what is queued, and its status every :data:`~.node_link.STATUS_INTERVAL_S`. ZeroMQ connects and reconnects by
itself (every :data:`RECONNECT_MS`); a frame the socket cannot take (no central daemon, or its queue full) waits at
the head of the queue, and new frames are dropped once the queue is full, so a node that lost its central daemon
holds at most ``central.queue`` frames when it comes back (the first of the outage: the assembler counts them
late, or unmatched).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import random
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence

import zmq
import zmq.auth

from mocapd.daemon.core.config import CentralConfig, NodeConfig
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.core.link import LinkError
from mocapd.daemon.stages.detect import Centroids, Detector
from mocapd.drivers.camera import Camera, TriggerMode

from .capture import CameraEvent, CameraThread
from .devices import Devices
from .node_clock import NodeClock
from .node_link import (
    LOG_EVERY,
    NODE,
    STATUS_INTERVAL_S,
    CameraChange,
    CameraCounters,
    CentroidFrame,
    NodeStatus,
    Ping,
    Pong,
    Refusal,
)

log = logging.getLogger(__name__)

RECONNECT_MS = 100
"""ZeroMQ tries to connect again this often (ms) while the central daemon is not there."""
SEND_HWM = 16
"""Messages ZeroMQ itself queues for the central daemon: few, so that the link's queue is the one that counts."""
TICK_S = 0.05
"""The link's thread wakes at least this often (to send its status, and to stop)."""
JOIN_TIMEOUT_S = 5.0


def curve_client(socket: zmq.Socket, central: CentralConfig) -> None:
    """Make ``socket`` a CURVE client of the central daemon, as ``central`` says (nothing without keys).
    ConfigError naming the key and the file when one cannot be read or lacks what it must hold."""
    if central.curve_server_key is None:
        return
    try:
        server, _ = zmq.auth.load_certificate(central.curve_server_key)
    except (OSError, ValueError) as e:
        raise ConfigError(f"central.curve_server_key: cannot read {central.curve_server_key}: {e}") from e
    try:
        public, secret = zmq.auth.load_certificate(central.curve_secret_key)
    except (OSError, ValueError) as e:
        raise ConfigError(f"central.curve_secret_key: cannot read {central.curve_secret_key}: {e}") from e
    if secret is None:
        raise ConfigError(
            f"central.curve_secret_key: {central.curve_secret_key} holds no secret key (the *.key_secret file)"
        )
    socket.curve_serverkey, socket.curve_publickey, socket.curve_secretkey = server, public, secret


@dataclasses.dataclass
class LinkCounters:
    """The node link's counters."""

    sent: int = 0
    """Centroid frames sent."""
    dropped: int = 0
    """Centroid frames dropped: the queue was full."""
    peak: int = 0
    """The most frames the queue has held."""
    refused: int = 0
    """Refusals received from the central daemon."""
    garbled: int = 0
    """Messages received that were not the link's (another version, bytes that do not read)."""


class NodeLink:
    """The link of node ``name`` (its cameras ``camera_ids``, their counters from ``cameras``) to the central
    daemon at ``central.endpoint``, its times read on ``clock``. :meth:`run` is its thread, until ``stopping`` is
    set."""

    def __init__(
        self,
        name: str,
        camera_ids: Sequence[str],
        central: CentralConfig,
        *,
        clock: NodeClock,
        cameras: Callable[[], tuple[CameraCounters, ...]],
        stopping: threading.Event,
        context: zmq.Context,
    ):
        self.name, self.camera_ids, self.clock = name, tuple(camera_ids), clock
        self.session = random.getrandbits(63)
        self.counters = LinkCounters()
        self._capacity = central.queue
        self._queue: deque[Centroids | CameraEvent] = deque()
        self._events = 0
        """Camera events in the queue (they are never dropped, nor counted in its capacity)."""
        self._lock = threading.Lock()
        self._wake = os.eventfd(0, os.EFD_NONBLOCK | os.EFD_CLOEXEC)
        self._cameras, self._stopping = cameras, stopping
        self.socket = context.socket(zmq.DEALER)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.SNDHWM, SEND_HWM)
        self.socket.setsockopt(zmq.IMMEDIATE, 1)  # no queueing for a connection not made
        self.socket.setsockopt(zmq.RECONNECT_IVL, RECONNECT_MS)
        try:
            curve_client(self.socket, central)
            self.socket.connect(central.endpoint)
        except zmq.ZMQError as e:
            self.close()
            raise ConfigError(f"central.endpoint: cannot connect to {central.endpoint}: {e}") from e
        except BaseException:
            self.close()
            raise
        self.endpoint = central.endpoint

    @property
    def queued(self) -> int:
        return len(self._queue) - self._events

    def offer(self, centroids: Centroids) -> bool:
        """Queue a camera's centroids (from its thread, without waiting); False when the queue is full (dropped)."""
        with self._lock:
            if len(self._queue) - self._events >= self._capacity:
                self.counters.dropped += 1
                return False
            self._queue.append(centroids)
            self.counters.peak = max(self.counters.peak, len(self._queue) - self._events)
        os.eventfd_write(self._wake, 1)
        return True

    def event(self, event: CameraEvent) -> None:
        """Queue a camera's coming or going (never dropped)."""
        with self._lock:
            self._queue.append(event)
            self._events += 1
        os.eventfd_write(self._wake, 1)

    def status(self) -> NodeStatus:
        c = self.counters
        return NodeStatus(
            self.name, self.session, self.camera_ids, self.queued, self._capacity, c.sent, c.dropped, self._cameras()
        )

    def run(self) -> None:
        """The link's thread: pings answered, the queue sent, the status every STATUS_INTERVAL_S."""
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        poller.register(self._wake, zmq.POLLIN)
        next_status = 0.0
        while not self._stopping.is_set():
            waiting = bool(self._queue)
            timeout_ms = TICK_S * 1000 if not waiting else RECONNECT_MS / 10
            events = dict(poller.poll(timeout_ms))
            if self._wake in events:
                try:
                    os.eventfd_read(self._wake)
                except BlockingIOError:
                    pass
            if self.socket in events:
                self._receive()
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + STATUS_INTERVAL_S
                self._send(NODE.encode(self.status()))
            self._drain()

    def _receive(self) -> None:
        while True:
            try:
                data = self.socket.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            t_received = self.clock.now()
            try:
                message = NODE.decode(data)
            except LinkError as e:
                self.counters.garbled += 1
                if self.counters.garbled % LOG_EVERY == 1:
                    log.warning("%s: %s (%d such messages so far)", self.endpoint, e, self.counters.garbled)
                continue
            if isinstance(message, Ping):
                self._send(NODE.encode(Pong(message.seq, message.t_sent_ns, t_received, self.clock.now())))
            elif isinstance(message, Refusal):
                self.counters.refused += 1
                if self.counters.refused == 1:
                    log.error("the central daemon at %s refuses this node: %s", self.endpoint, message.reason)
            else:
                self.counters.garbled += 1
                log.warning("%s: a %s is not for a node", self.endpoint, type(message).__name__)

    def _drain(self) -> None:
        """Send from the head of the queue until it is empty or the socket takes no more."""
        while self._queue:
            item = self._queue[0]
            if isinstance(item, CameraEvent):
                data = NODE.encode(CameraChange(item.camera_id, item.opened, item.ended))
            else:
                c = dataclasses.replace(item, t_host_ns=self.clock.of(item.t_host_ns))
                data = NODE.encode(CentroidFrame(self.clock.now(), c))
            if not self._send(data):
                return
            with self._lock:
                self._queue.popleft()
                if isinstance(item, CameraEvent):
                    self._events -= 1
                else:
                    self.counters.sent += 1

    def _send(self, data: bytes) -> bool:
        try:
            self.socket.send(data, zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def close(self) -> None:
        self.socket.close(linger=0)
        os.close(self._wake)


class Node:
    """Node ``config.name``: a camera thread per camera of ``cameras`` (unopened devices, in the order of
    ``config.capture.cameras``) and the link to the central daemon. :meth:`start` opens the cameras and starts the
    threads; :meth:`close` stops and closes everything."""

    def __init__(
        self,
        config: NodeConfig,
        cameras: Sequence[Camera],
        *,
        clock: NodeClock | None = None,
        context: zmq.Context | None = None,
    ):
        self.config = config
        self.stopping = threading.Event()
        self._own_context = context is None
        self._context = zmq.Context() if context is None else context
        ids = [c.id for c in config.capture.cameras]
        self.link = NodeLink(
            config.name,
            ids,
            config.central,
            clock=clock or NodeClock(),
            cameras=self._camera_counters,
            stopping=self.stopping,
            context=self._context,
        )
        self.cameras = [
            CameraThread(
                cam,
                cid,
                Detector(),  # replaced once the camera is open (its resolution known: its mask)
                settings=config.capture,
                stopping=self.stopping,
                emit=self.link.offer,
                event=self.link.event,
            )
            for cam, cid in zip(cameras, ids)
        ]
        trigger = TriggerMode.EXTERNAL if config.sync == "hardware" else TriggerMode.FREE_RUN
        self.devices = Devices(self.cameras, None, config.capture, trigger_mode=trigger)
        self._threads: list[threading.Thread] = []

    def _camera_counters(self) -> tuple[CameraCounters, ...]:
        return tuple(
            CameraCounters(t.camera_id, c.frames, c.incomplete, c.dropped, c.errors, c.stalls, t.lost)
            for t, c in ((t, t.counters) for t in self.cameras)
        )

    def start(self) -> Node:
        """Open the cameras (DeviceError when one cannot be; ConfigError for a mask of another size) and start the
        camera threads and the link's."""
        self.devices.open()
        try:
            for t in self.cameras:
                t.detector = Detector.of_camera(self.config.detect, t.camera_id, t.camera.info.resolution)
        except BaseException:
            self.devices.close()
            raise
        link = threading.Thread(target=self.link.run, name="node-link", daemon=True)
        self._threads = [*self.cameras, link]
        for t in self._threads:
            t.start()
        log.info(
            "node %s: %d cameras (%s sync), sending to %s",
            self.config.name,
            len(self.cameras),
            self.config.sync,
            self.link.endpoint,
        )
        return self

    def close(self) -> None:
        self.stopping.set()
        for t in self._threads:
            t.join(JOIN_TIMEOUT_S)
            if t.is_alive():
                log.error("thread %s did not stop within %.0f s", t.name, JOIN_TIMEOUT_S)
        self.devices.close()
        self.link.close()
        if self._own_context:
            self._context.term()
