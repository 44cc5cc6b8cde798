"""The central daemon's end of the camera nodes' links (:mod:`.node_link`; the node's end is :mod:`.node`): one
thread owns the ROUTER socket (``[nodes]``, bound as the daemon's other sockets are, CURVE and its allow-list
included: :mod:`.sockets`), admits the nodes, estimates their clocks and hands their cameras' centroids and
comings and goings to the intake as a local camera thread would (``offer``, ``event``): to the assembler a node's
camera is a camera like another.

A camera of the central daemon's config whose URL is ``node://NODE/CAMID`` (:func:`parse_node_url`) is camera CAMID
of the node named NODE. A node is admitted by its :class:`~.node_link.NodeStatus` when its name is one the config
has and its cameras are the ones the config gives it; else it is sent a :class:`~.node_link.Refusal` naming why,
and counted. An admitted node is pinged every :data:`PING_INTERVAL_S` (:mod:`.node_clock` makes the estimate); its
frames are taken once its clock is estimated, their ``t_host_ns`` converted to this host's clock, their centroids
undistorted with the current calibration (a node detects without one: the calibration lives here, and a new one
applies to the nodes' cameras at once), and named as the config names the camera. A node silent for
:data:`~.node_link.SILENT_S`, or one that comes back as a new run (another ``session``), has its cameras lost
until it is admitted again. A message that does not read, from a node or not, is counted and logged, and the next
is read as usual; a node refused by CURVE (a key not in ``curve_clients``) never gets a message through, and its
handshakes are counted from the socket's monitor.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from urllib.parse import urlsplit

import numpy as np
import zmq
import zmq.utils.monitor

from mocapd.daemon.core.config import NodesConfig
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.core.link import LinkError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.wire.messages import NodeReport

from .capture import CameraEvent
from .node_clock import ClockEstimator
from .node_link import LOG_EVERY, NODE, SILENT_S, CameraChange, CentroidFrame, NodeStatus, Ping, Pong, Refusal
from .sockets import BoundSocket

log = logging.getLogger(__name__)

SCHEME = "node"
PING_INTERVAL_S = 0.05
"""Each admitted node's clock is asked this often."""
TICK_MS = 20
"""The receiver's thread wakes at least this often (pings, silences, stopping)."""
LATENCIES = 2000
"""The link latencies kept per node for ``status`` (their p50 and p99)."""


def parse_node_url(url: str) -> tuple[str, str] | None:
    """The node's name and its camera's id of a ``node://NODE/CAMID`` URL; None for another scheme. ConfigError
    for a node URL without both."""
    parts = urlsplit(url)
    if parts.scheme != SCHEME:
        return None
    camera = parts.path.strip("/")
    if not parts.netloc or not camera or "/" in camera:
        raise ConfigError(f"{url}: a node's camera is node://NODE/CAMID (NODE: the node's name in its config)")
    return parts.netloc, camera


@dataclasses.dataclass
class NodeCounters:
    """One node's counters, as the central daemon sees it."""

    frames: int = 0
    """Centroid frames handed to the intake."""
    inbox_dropped: int = 0
    """Centroid frames the intake had no room for."""
    unsynced: int = 0
    """Centroid frames that came before the node's clock was estimated, left out."""
    admissions: int = 0
    """Times the node was admitted (its first start, then each restart or return after a silence)."""
    refused: int = 0
    """Times it was refused (:class:`~.node_link.Refusal`)."""


class NodeState:
    """What the receiver knows of node ``name``, whose cameras ``cameras`` (the node's id → the config's) are."""

    def __init__(self, name: str, cameras: Mapping[str, str]):
        self.name, self.cameras = name, dict(cameras)
        self.identity: bytes | None = None
        """The node's ZeroMQ routing id while it is admitted."""
        self.session: int | None = None
        self.heard_ns = 0
        self.next_ping_ns = 0
        self.pings: dict[int, int] = {}
        """Ping seq → when it was sent, for the pings not answered yet."""
        self.clock = ClockEstimator()
        self.status: NodeStatus | None = None
        """The node's latest status."""
        self.lost: set[str] = set(self.cameras.values())
        """Its cameras (the config's ids) that are not delivering: all of them while it is not admitted."""
        self.latencies_ns: deque[int] = deque(maxlen=LATENCIES)
        self.counters = NodeCounters()

    @property
    def admitted(self) -> bool:
        return self.identity is not None


class NodeReceiver:
    """The cameras ``remote`` (the config's camera id → the node's name and its camera id) fed by their nodes over
    the ROUTER socket ``settings`` binds, to ``offer`` (False: no room, counted) and ``event``, each frame's
    centroids shown to ``keep`` first (the recorder's tap), as a camera thread does; undistorted with
    ``calibration()``. :meth:`run` is the receiver's thread, until ``stopping`` is set."""

    def __init__(
        self,
        remote: Mapping[str, tuple[str, str]],
        settings: NodesConfig,
        *,
        offer: Callable[[Centroids], bool],
        event: Callable[[CameraEvent], None],
        keep: Callable[[Centroids], None],
        calibration: Callable[[], Calibration],
        stopping: threading.Event,
        context: zmq.Context,
    ):
        by_node: dict[str, dict[str, str]] = {}
        for camera_id, (node, node_camera) in remote.items():
            by_node.setdefault(node, {})[node_camera] = camera_id
        self.nodes = {name: NodeState(name, cameras) for name, cameras in by_node.items()}
        self._offer, self._event, self._keep = offer, event, keep
        self._calibration, self._stopping = calibration, stopping
        self.garbled = 0
        """Messages that did not read as the link's (another version, bytes that do not, a message for a node)."""
        self.strangers = 0
        """Messages from a peer not admitted (but its NodeStatus), left out."""
        self.refused = 0
        """Nodes refused: unknown names or cameras (each NodeStatus refused counts)."""
        self.auth_failed = 0
        """Handshakes the socket refused: a node whose key is not in ``curve_clients`` (or a peer without CURVE)."""
        self._bound = BoundSocket(zmq.ROUTER, settings, section="nodes", context=context)
        self.socket = self._bound.socket
        self.endpoint = self._bound.endpoint
        self._monitor = self.socket.get_monitor_socket(
            zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
        )
        self._seq = 0

    def start(self) -> None:
        """Every remote camera is lost until its node is admitted."""
        for node in self.nodes.values():
            for camera_id in node.cameras.values():
                self._event(CameraEvent(camera_id, opened=False))

    def lost(self) -> set[str]:
        """The remote cameras that are not delivering."""
        return set().union(*(node.lost for node in self.nodes.values()))

    def run(self) -> None:
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        poller.register(self._monitor, zmq.POLLIN)
        while not self._stopping.is_set():
            events = dict(poller.poll(TICK_MS))
            if self._monitor in events:
                self._watch()
            if self.socket in events:
                self._receive()
            now_ns = time.monotonic_ns()
            for node in self.nodes.values():
                if not node.admitted:
                    continue
                if now_ns - node.heard_ns > SILENT_S * 1e9:
                    log.warning("node %s: silent for %.1f s: its cameras are lost", node.name, SILENT_S)
                    self._leave(node)
                elif now_ns >= node.next_ping_ns:
                    self._ping(node, now_ns)

    def _watch(self) -> None:
        while True:
            try:
                event = zmq.utils.monitor.recv_monitor_message(self._monitor, zmq.NOBLOCK)
            except zmq.Again:
                return
            self.auth_failed += 1
            log.warning("nodes: a peer's handshake refused (%s)", event["endpoint"].decode(errors="replace"))

    def _receive(self) -> None:
        while True:
            try:
                identity, data = self.socket.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            except ValueError:  # not two frames: not a DEALER's message
                self._garbled("a message that is not one frame")
                continue
            now_ns = time.monotonic_ns()
            try:
                message = NODE.decode(data)
            except LinkError as e:
                self._garbled(str(e))
                continue
            if isinstance(message, NodeStatus):
                self._status(identity, message, now_ns)
                continue
            node = self._sender(identity)
            if node is None:
                self.strangers += 1
                continue
            node.heard_ns = now_ns
            if isinstance(message, CentroidFrame):
                self.take(node, message, now_ns)
            elif isinstance(message, Pong):
                t1 = node.pings.pop(message.seq, None)
                if t1 is not None:
                    node.clock.add(t1, message.t_received_ns, message.t_sent_ns, now_ns)
            elif isinstance(message, CameraChange):
                self._change(node, message)
            else:
                self._garbled(f"node {node.name} sent a {type(message).__name__} (the central daemon's)")

    def _garbled(self, what: str) -> None:
        """Count a message that is not the link's, and log it: the first, then one in :data:`LOG_EVERY`."""
        self.garbled += 1
        if self.garbled % LOG_EVERY == 1:
            log.warning("nodes: %s (%d such messages so far)", what, self.garbled)

    def _sender(self, identity: bytes) -> NodeState | None:
        for node in self.nodes.values():
            if node.identity == identity:
                return node
        return None

    def _status(self, identity: bytes, status: NodeStatus, now_ns: int) -> None:
        node = self.nodes.get(status.node)
        reason = None
        if node is None:
            reason = f"no node {status.node!r} in the central daemon's config (it has {', '.join(self.nodes)})"
        elif set(status.camera_ids) != set(node.cameras):
            reason = (
                f"node {status.node!r} has cameras {', '.join(status.camera_ids)}; the central daemon's config "
                f"gives it {', '.join(node.cameras)}"
            )
        if reason is not None:
            self.refused += 1
            if node is not None:
                node.counters.refused += 1
            if self.refused == 1 or (node is not None and node.counters.refused == 1):
                log.error("nodes: refused: %s", reason)
            self.socket.send_multipart([identity, NODE.encode(Refusal(reason))])
            return
        if node.admitted and (node.identity != identity or node.session != status.session):
            log.warning("node %s: a new run of it: its cameras are lost until it is admitted again", node.name)
            self._leave(node)
        if not node.admitted:
            node.identity, node.session = identity, status.session
            node.clock = ClockEstimator()
            node.pings.clear()
            node.counters.admissions += 1
            log.info("node %s admitted (%d cameras)", node.name, len(node.cameras))
            self._ping(node, now_ns)
        node.heard_ns, node.status = now_ns, status

    def _leave(self, node: NodeState) -> None:
        node.identity = node.session = None
        for camera_id in node.cameras.values():
            if camera_id not in node.lost:
                node.lost.add(camera_id)
                self._event(CameraEvent(camera_id, opened=False))

    def _ping(self, node: NodeState, now_ns: int) -> None:
        self._seq += 1
        node.pings = {seq: t for seq, t in node.pings.items() if now_ns - t < SILENT_S * 1e9}
        node.next_ping_ns = now_ns + int(PING_INTERVAL_S * 1e9)
        t_sent_ns = time.monotonic_ns()
        node.pings[self._seq] = t_sent_ns
        self.socket.send_multipart([node.identity, NODE.encode(Ping(self._seq, t_sent_ns))])

    def _change(self, node: NodeState, change: CameraChange) -> None:
        camera_id = node.cameras.get(change.camera_id)
        if camera_id is None:
            self._garbled(f"node {node.name} has no camera {change.camera_id!r}")
            return
        (node.lost.discard if change.opened else node.lost.add)(camera_id)
        self._event(CameraEvent(camera_id, opened=change.opened, ended=change.ended))

    def take(self, node: NodeState, frame: CentroidFrame, now_ns: int) -> None:
        """A frame of admitted ``node``, arrived at ``now_ns`` (the receiver's thread; ``bench/bench_nodes.py``
        times it): counted unsynced before the node's clock has an estimate, else its host time converted, its
        centroids undistorted, named as the config names its camera, kept and offered (a camera of the node's that
        was lost is opened first)."""
        c = frame.centroids
        camera_id = node.cameras.get(c.camera_id)
        if camera_id is None:
            self._garbled(f"node {node.name} has no camera {c.camera_id!r}")
            return
        clock = node.clock.estimate
        if clock is None:
            node.counters.unsynced += 1
            return
        if camera_id in node.lost:  # its first frame since the node was admitted: the camera is back
            node.lost.discard(camera_id)
            self._event(CameraEvent(camera_id, opened=True))
        node.latencies_ns.append(now_ns - clock.to_central(frame.t_sent_ns))
        camera = self._calibration().camera(camera_id)
        t_host_ns, uv = clock.to_central(c.t_host_ns), camera.undistort(c.raw_px)
        ours = Centroids(camera_id, c.frame_id, c.trigger_index, c.t_device_ns, t_host_ns, uv, c.raw_px, c.area_px,
                         c.diameter_px, c.roundness, c.flags)  # fmt: skip
        self._keep(ours)
        if self._offer(ours):
            node.counters.frames += 1
        else:
            node.counters.inbox_dropped += 1

    def stages(self) -> dict[str, dict[str, int]]:
        """``status``'s ``nodes`` stage (what no one node is counted for), and a ``capture.ID`` stage per camera of
        a node, as the node last reported it (:class:`~.node_link.CameraCounters`), as a local camera's."""
        stages = {
            "nodes": {
                "dropped": self.strangers + self.garbled,
                "garbled": self.garbled,
                "strangers": self.strangers,
                "refused": self.refused,
                "auth_failed": self.auth_failed,
            }
        }
        for node in self.nodes.values():
            for camera in node.status.cameras if node.status is not None else ():
                counters = dataclasses.asdict(camera)
                del counters["camera_id"]
                stages[f"capture.{node.cameras[camera.camera_id]}"] = {**counters, "lost": int(camera.lost)}
        return stages

    def reports(self) -> dict[str, NodeReport]:
        """``status``'s ``nodes``: each node, whether it is connected, its clock now (offset node − central, its
        uncertainty, drift), its link's latency (node send → here, p50 and p99 of the last :data:`LATENCIES`
        frames), its queue and what it dropped, and its counters (:class:`NodeCounters`)."""
        now_ns = time.monotonic_ns()
        reports = {}
        for node in self.nodes.values():
            clock, status, c = node.clock.estimate, node.status, node.counters
            p50, p99 = np.percentile(node.latencies_ns, (50, 99)) / 1e3 if node.latencies_ns else (None, None)
            node_dropped = status.dropped if status is not None else 0
            reports[node.name] = NodeReport(
                connected=node.admitted,
                cameras=dict(node.cameras),
                clock_offset_us=None if clock is None else clock.offset_at(now_ns) / 1e3,
                clock_uncertainty_us=None if clock is None else clock.uncertainty_ns / 1e3,
                clock_drift_ppm=None if clock is None else clock.drift * 1e6,
                clock_exchanges=0 if clock is None else clock.exchanges,
                latency_p50_us=None if p50 is None else float(p50),
                latency_p99_us=None if p99 is None else float(p99),
                queued=status.queued if status is not None else 0,
                queue_capacity=status.capacity if status is not None else 0,
                sent=status.sent if status is not None else 0,
                dropped=node_dropped + c.inbox_dropped,
                **dataclasses.asdict(c),
            )
        return reports

    def close(self) -> None:
        self.socket.disable_monitor()
        self._monitor.close(linger=0)
        self._bound.close()
