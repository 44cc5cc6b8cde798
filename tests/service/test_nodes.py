"""The node link in one process, over real ZeroMQ sockets on loopback: a node's link (:class:`NodeLink`), or a
whole node with simulated cameras (:class:`Node`), and the central daemon's receiver (:class:`NodeReceiver`) with
the intake's callables recorded; the messages' encoding; the clock estimator on synthetic exchanges."""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq
import zmq.auth
from message_support import status, validate
from zmq_support import LOOPBACK_ANY

from mocapd.daemon.core.config import (
    CameraConfig,
    CameraDetectConfig,
    CaptureConfig,
    CentralConfig,
    DetectConfig,
    NodeConfig,
    NodesConfig,
    SyncConfig,
)
from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.core.link import LinkError
from mocapd.daemon.service.capture import CameraEvent
from mocapd.daemon.service.node import Node, NodeLink
from mocapd.daemon.service.node_clock import CHUNK, CHUNKS, ClockEstimator, NodeClock
from mocapd.daemon.service.node_link import NODE, CameraCounters, CentroidFrame, NodeStatus, Ping, Pong, Refusal
from mocapd.daemon.service.nodes import NodeReceiver, parse_node_url
from mocapd.daemon.stages.assemble import SoftwareAssembler
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.wire import messages
from mocapd.drivers.registry import camera_for_url
from mocapd.sim.rig import CameraPlacement, RigSpec, build, calibration
from mocapd.sim.world import SimSpec, SimWorld, install

OFFSET_NS = 37_000_000
DRIFT_PPM = 100.0


def _centroids(camera_id: str, frame_id: int, t_host_ns: int, n: int = 3) -> Centroids:
    raw = np.arange(2 * n, dtype=float).reshape(n, 2) * 100 + 50
    return Centroids(
        camera_id, frame_id, None, 10**9 + frame_id, t_host_ns, raw, raw, np.ones(n), np.ones(n), np.ones(n),
        np.zeros(n, np.uint8),
    )  # fmt: skip


def test_every_message_reads_back_and_bytes_that_are_not_one_are_refused():
    c = _centroids("left", 7, 123)
    for message in (
        NodeStatus("a", 2**62, ("left", "right"), 3, 64, 10, 1, (CameraCounters("left", 5, 1, 3, 0, 2, True),)),
        Ping(4, 99),
        Pong(4, 99, 100, 101),
        Refusal("no node 'z'"),
    ):
        assert NODE.decode(NODE.encode(message)) == message
    got = NODE.decode(NODE.encode(CentroidFrame(5, dataclasses.replace(c, trigger_index=9)))).centroids
    assert (got.camera_id, got.frame_id, got.trigger_index, got.t_host_ns) == ("left", 7, 9, 123)
    for name in ("uv_px", "raw_px", "area_px", "diameter_px", "roundness", "flags"):
        assert (
            np.array_equal(getattr(got, name), getattr(c, name)) and getattr(got, name).dtype == getattr(c, name).dtype
        )
    with pytest.raises(ValueError, match="shapes"):
        NODE.encode(CentroidFrame(5, dataclasses.replace(c, flags=c.flags[:2])))
    data = NODE.encode(CentroidFrame(5, c))
    with pytest.raises(LinkError, match="does not read"):
        NODE.decode(data[:-5])
    with pytest.raises(LinkError, match="beyond its fields"):
        NODE.decode(data + b"\0")
    with pytest.raises(LinkError, match="version 2 of the protocol"):
        NODE.decode(data[:4] + (2).to_bytes(2, "little") + data[6:])


def test_node_urls_name_the_node_and_its_camera():
    assert parse_node_url("node://gait-a/cam3") == ("gait-a", "cam3")
    assert parse_node_url("node://10.0.0.5:5590/left") == ("10.0.0.5:5590", "left")
    assert parse_node_url("sim://cam3") is None
    with pytest.raises(ConfigError, match="node://NODE/CAMID"):
        parse_node_url("node://gait-a")


def test_a_node_off_loopback_needs_curve_keys():
    with pytest.raises(ValueError, match="not loopback and has no CURVE keys"):
        CentralConfig(endpoint="tcp://10.0.0.1:5572")
    with pytest.raises(ValueError, match="go together"):
        CentralConfig(curve_server_key="server.key")


def test_the_clock_estimate_follows_an_offset_and_a_drift_within_its_stated_uncertainty():
    """A node clock +37 ms and 100 ppm fast, one-way delays of 30 µs plus an exponential queueing of mean 50 µs
    each way, drawn apart (a switched LAN under load), an exchange every 0.1 s for twice the window: after every
    exchange the estimate (at its latest exchange) is within its stated uncertainty of the truth, and once the
    window is full within 0.2 ms, its drift within 10 ppm (the best exchanges' errors, tens of µs, over the
    window's 25.6 s), its conversion of a node time back to the central one within the uncertainty too."""
    rng = np.random.default_rng(3)
    estimator = ClockEstimator()
    t0, period = 5 * 10**12, 100_000_000

    def node(t):
        return t + OFFSET_NS + DRIFT_PPM * 1e-6 * (t - t0)

    for k in range(CHUNK * CHUNKS * 2):
        t1 = t0 + k * period
        there, back = 30_000 + rng.exponential(50_000, 2)
        t2 = t1 + there  # (central time when the node receives the ping)
        t3 = t2 + 20_000
        e = estimator.add(t1, round(node(t2)), round(node(t3)), round(t3 + back))
        assert abs(e.offset_ns - (node(e.t_ref_ns) - e.t_ref_ns)) <= e.uncertainty_ns, (k, e)
    assert e.uncertainty_ns < 200_000 and e.exchanges == CHUNK * CHUNKS * 2
    assert abs(e.drift - DRIFT_PPM * 1e-6) < 10e-6
    assert abs(e.to_central(round(node(e.t_ref_ns))) - e.t_ref_ns) <= e.uncertainty_ns


def test_the_first_exchange_gives_an_offset_and_a_negative_round_trip_is_ignored():
    estimator = ClockEstimator()
    e = estimator.add(1000, 1000 + OFFSET_NS + 40, 1000 + OFFSET_NS + 60, 1100)
    assert e.offset_ns == OFFSET_NS and e.drift == 0 and e.uncertainty_ns == 40 and e.t_ref_ns == 1050
    assert estimator.add(2000, 10, 20, 2001) is e and estimator.exchanges == 1


class Intake:
    """The intake's callables, recorded."""

    def __init__(self):
        self.offered: list[Centroids] = []
        self.events: list[CameraEvent] = []
        self.kept: list[Centroids] = []
        self.room = True

    def offer(self, c: Centroids) -> bool:
        if self.room:
            self.offered.append(c)
        return self.room

    def event(self, e: CameraEvent) -> None:
        self.events.append(e)


def _until(condition, *, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError("not within the time")
        time.sleep(0.01)


def _central(**socket):
    """A receiver for cameras ``left`` and ``right`` (node ``a``'s ``c1`` and ``c2``) and ``far`` (node ``b``'s
    ``c1``) of a rig with lens distortion, its thread running, its socket as ``socket`` (NodesConfig's arguments;
    by default on a loopback port the system chooses) says; and the recorded intake."""
    places = tuple(CameraPlacement(n, (x, -3000.0, 2200.0)) for n, x in (("left", -3e3), ("right", 3e3), ("far", 0.0)))
    cal = calibration(build(RigSpec(camera=places, distortion=(-0.1, 0.02, 0.0, 0.0, 0.0))))
    intake, stopping, ctx = Intake(), threading.Event(), zmq.Context()
    receiver = NodeReceiver(
        {"left": ("a", "c1"), "right": ("a", "c2"), "far": ("b", "c1")},
        NodesConfig(**{"endpoint": LOOPBACK_ANY, **socket}),
        offer=intake.offer,
        event=intake.event,
        keep=intake.kept.append,
        calibration=lambda: cal,
        stopping=stopping,
        context=ctx,
    )
    receiver.start()
    thread = threading.Thread(target=receiver.run, daemon=True)
    thread.start()
    yield receiver, intake, cal, ctx
    stopping.set()
    thread.join()
    receiver.close()
    ctx.term()


@pytest.fixture
def central():
    yield from _central()


def _node(receiver, ctx, name="a", cameras=("c1", "c2"), clock=None, **keys):
    stopping = threading.Event()
    link = NodeLink(
        name,
        cameras,
        CentralConfig(endpoint=receiver.endpoint, **keys),
        clock=clock or NodeClock(),
        cameras=lambda: tuple(CameraCounters(c, 7, 1, 0, 0, 2, False) for c in cameras),
        stopping=stopping,
        context=ctx,
    )
    thread = threading.Thread(target=link.run, daemon=True)
    thread.start()
    return link, lambda: (stopping.set(), thread.join(), link.close())


def test_a_node_is_admitted_its_clock_estimated_and_its_frames_taken_as_the_central_daemon_names_them(central):
    """A node whose clock is 37 ms ahead and 100 ppm fast: admitted, its frames' host times in the central clock
    to within the estimate's uncertainty, their centroids undistorted with the central calibration, their cameras
    named as the central config names them; silent, its cameras lost."""
    receiver, intake, cal, ctx = central
    assert {e.camera_id for e in intake.events if not e.opened} == {"left", "right", "far"}
    clock = NodeClock(offset_ns=OFFSET_NS, drift_ppm=DRIFT_PPM)
    link, stop = _node(receiver, ctx, clock=clock)
    try:
        _until(lambda: receiver.nodes["a"].clock.exchanges >= 5)
        sent_ns = {}
        for k in range(20):
            t = time.monotonic_ns()
            sent_ns[k] = t
            assert link.offer(_centroids("c1" if k % 2 else "c2", k, t))
        _until(lambda: len(intake.offered) == 20)
        assert intake.kept == intake.offered
        estimate = receiver.nodes["a"].clock.estimate
        assert (
            abs(estimate.offset_at(time.monotonic_ns()) - clock.now() + time.monotonic_ns()) < estimate.uncertainty_ns
        )
        for c in intake.offered:
            assert c.camera_id == ("left" if c.frame_id % 2 else "right")
            assert abs(c.t_host_ns - sent_ns[c.frame_id]) <= estimate.uncertainty_ns + 1000
            assert np.allclose(c.uv_px, cal.camera(c.camera_id).undistort(c.raw_px))
            assert not np.allclose(c.uv_px, c.raw_px)  # (the rig's lenses do distort)
        assert [e.opened for e in intake.events[3:]] == [True, True]
        report = receiver.reports()["a"]
        assert report.connected and report.frames == 20 and report.cameras == {"c1": "left", "c2": "right"}
        truth_us = (clock.now() - time.monotonic_ns()) / 1e3
        assert abs(report.clock_offset_us - truth_us) < report.clock_uncertainty_us + 1  # (+ the µs between the two)
        assert 0 < report.latency_p50_us <= report.latency_p99_us and report.dropped == 0
        validate("status", json.loads(messages.status(status(nodes=receiver.reports()), t_publish_ns=1)[1]))
        assert receiver.stages()["capture.left"] == {
            "frames": 7, "incomplete": 1, "dropped": 0, "errors": 0, "stalls": 2, "lost": 0
        }  # (node a's c1, as it reports it)  # fmt: skip
    finally:
        stop()
    _until(lambda: not receiver.nodes["a"].admitted, timeout_s=3.0)
    assert receiver.lost() == {"left", "right", "far"}
    assert [e.opened for e in intake.events[-2:]] == [False, False]


def test_a_node_with_other_cameras_or_another_name_is_refused_and_counted_and_garbage_is_counted(central):
    receiver, intake, _, ctx = central
    link, stop = _node(receiver, ctx, cameras=("c1", "c3"))
    other, stop_other = _node(receiver, ctx, name="z", cameras=("c1",))
    try:
        _until(lambda: link.counters.refused and other.counters.refused)
        assert receiver.stages()["nodes"]["refused"] >= 2 and not receiver.nodes["a"].admitted
        assert link.offer(_centroids("c1", 0, time.monotonic_ns()))
        _until(lambda: receiver.strangers >= 1)
    finally:
        stop()
        stop_other()
    with ctx.socket(zmq.DEALER) as garbage:
        garbage.connect(receiver.endpoint)
        garbage.send(b"MNOD\x01\x00\x11\x00 not a frame")
        garbage.send(b"hello")
        _until(lambda: receiver.garbled >= 2)
    assert intake.offered == [] and receiver.stages()["nodes"]["garbled"] == 2


def test_a_node_is_admitted_again_by_a_central_daemon_started_again_on_its_endpoint():
    """The central daemon stops and starts again on the same endpoint: the node reconnects by itself, is admitted
    by its next status within a second, and its new frames are taken (those sent meanwhile went with the closed
    connection, which ZeroMQ drops, or come before the node is admitted again: a stranger's, counted)."""
    first = _central()
    receiver, _, _, _ = next(first)
    endpoint = receiver.endpoint
    node_ctx = zmq.Context()
    link, stop = _node(receiver, node_ctx)
    try:
        _until(lambda: receiver.nodes["a"].clock.exchanges >= 1)
        next(first, None)  # the central daemon stops
        for k in range(3):
            assert link.offer(_centroids("c1", k, time.monotonic_ns()))
        again = _central(endpoint=endpoint)
        receiver, intake, _, _ = next(again)
        started = time.monotonic()
        _until(lambda: receiver.nodes["a"].clock.exchanges >= 1, timeout_s=3.0)
        assert time.monotonic() - started < 1.0  # (reconnected within 0.1 s, admitted by its next status)
        assert link.offer(_centroids("c1", 10, time.monotonic_ns()))
        _until(lambda: any(c.frame_id == 10 for c in intake.offered))
        node = receiver.nodes["a"]
        assert node.counters.admissions == 1 and len(intake.offered) <= 4 and intake.offered[-1].frame_id == 10
    finally:
        stop()
        next(again, None)
        node_ctx.term()


def test_a_full_queue_drops_the_new_frame_and_counts_it():
    """No central daemon: the first frame waits at the head, those behind it fill the queue, the rest are
    dropped."""
    ctx, stopping = zmq.Context(), threading.Event()
    link = NodeLink(
        "a",
        ("c1",),
        CentralConfig(endpoint="tcp://127.0.0.1:9", queue=4),
        clock=NodeClock(),
        cameras=lambda: (),
        stopping=stopping,
        context=ctx,
    )
    try:
        accepted = [link.offer(_centroids("c1", k, 0)) for k in range(6)]
        assert accepted == [True] * 4 + [False] * 2 and link.counters.dropped == 2 and link.queued == 4
        link.event(CameraEvent("c1", opened=False))  # never dropped
        assert link.queued == 4 and link.status().dropped == 2
    finally:
        link.close()
        ctx.term()


def _keys(folder) -> dict[str, str]:
    """CURVE key files in ``folder``: the server's, node ``a``'s and a stranger's (node ``b`` with a key the
    allow-list, ``folder/allowed``, does not have)."""
    allowed = folder / "allowed"
    allowed.mkdir()
    files = {}
    for name in ("server", "a", "stranger"):
        public, secret = zmq.auth.create_certificates(folder, name)
        files[name], files[f"{name}_secret"] = public, secret
    (allowed / "a.key").write_bytes(Path(files["a"]).read_bytes())
    files["allowed"] = str(allowed)
    return files


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    return _keys(tmp_path_factory.mktemp("curve"))


@pytest.fixture
def curve_central(keys):
    yield from _central(curve_secret_key=keys["server_secret"], curve_clients=keys["allowed"])


def test_over_curve_a_node_with_an_allowed_key_is_admitted_and_one_with_another_is_refused_and_counted(
    curve_central, keys
):
    receiver, intake, _, ctx = curve_central
    good, stop_good = _node(receiver, ctx, curve_server_key=keys["server"], curve_secret_key=keys["a_secret"])
    stranger = {"curve_server_key": keys["server"], "curve_secret_key": keys["stranger_secret"]}
    bad, stop_bad = _node(receiver, ctx, name="b", cameras=("c1",), **stranger)
    try:
        _until(lambda: receiver.nodes["a"].admitted and receiver.auth_failed >= 1)
        assert bad.offer(_centroids("c1", 0, time.monotonic_ns()))
        time.sleep(0.5)
        assert not receiver.nodes["b"].admitted and receiver.strangers == 0 and receiver.garbled == 0
        assert receiver.stages()["nodes"]["auth_failed"] == receiver.auth_failed >= 1
        assert bad.queued == 1 and bad.counters.sent == 0  # (the frame waits: the handshake never completes)
    finally:
        stop_good()
        stop_bad()


def test_a_node_runs_its_cameras_threads_with_its_own_detection_settings_and_masks(tmp_path):
    """``Node`` with two free-running simulated cameras named otherwise than the central daemon names them, one of
    them masked whole by a ``[detect.cameras.<id>]`` mask file: the receiver takes both cameras' frames, those of the
    masked one without a centroid, the other's with the markers it sees."""
    world = SimWorld(SimSpec(rig=RigSpec(cameras=2, resolution=(320, 256), focal_px=300.0)), realtime=True)
    mask = tmp_path / "all.png"
    cv2.imwrite(str(mask), np.full((256, 320), 255, np.uint8))
    intake, stopping, ctx = Intake(), threading.Event(), zmq.Context()
    receiver = NodeReceiver(
        {"cam0": ("lab", "masked"), "cam1": ("lab", "clear")},
        NodesConfig(endpoint=LOOPBACK_ANY),
        offer=intake.offer,
        event=intake.event,
        keep=intake.kept.append,
        calibration=world.calibration,
        stopping=stopping,
        context=ctx,
    )
    thread = threading.Thread(target=receiver.run, daemon=True)
    thread.start()
    config = NodeConfig(
        name="lab",
        sync="software",
        central=CentralConfig(endpoint=receiver.endpoint),
        capture=CaptureConfig(
            cameras=(CameraConfig("masked", "sim://cam0"), CameraConfig("clear", "sim://cam1")), rate_hz=20.0
        ),
        detect=DetectConfig(cameras={"masked": CameraDetectConfig(mask=str(mask))}),
    )
    install(world)
    node = None
    try:
        cameras = [camera_for_url(c.url, camera_id=c.id) for c in config.capture.cameras]
        node = Node(config, cameras, context=ctx).start()
        _until(lambda: {c.camera_id for c in intake.offered} == {"cam0", "cam1"} and len(intake.offered) >= 10)
    finally:
        if node is not None:
            node.close()
        install(None)
        stopping.set()
        thread.join()
        receiver.close()
        ctx.term()
        world.close()
    by_camera = {cid: [len(c) for c in intake.offered if c.camera_id == cid] for cid in ("cam0", "cam1")}
    assert set(by_camera["cam0"]) == {0} and min(by_camera["cam1"]) > 10, by_camera


def _assembled(frames: list[Centroids], tolerance_ms: float) -> list:
    """The frame sets the software assembler makes of ``frames`` taken in the order of their host times, each at
    its host time (as if each had come without delay: which node's link thread ran first on a loaded machine is
    not what is tested), and the rest at the end."""
    assembler = SoftwareAssembler(
        ("left", "right", "far"), SyncConfig(mode="software", software_tolerance_ms=tolerance_ms)
    )
    frames = sorted(frames, key=lambda c: c.t_host_ns)
    sets = [fs for c in frames for fs in assembler.process(c, now_ns=c.t_host_ns)]
    return sets + assembler.poll(now_ns=frames[-1].t_host_ns + 10**9)


def test_software_sync_across_two_nodes_assembles_each_set_of_one_instant_by_the_corrected_times(central):
    """Two nodes in software sync (no trigger board), each with a clock of its own: node a's (cameras c1, c2: the
    central ``left`` and ``right``) 37 ms ahead and 100 ppm fast, node b's (c1: ``far``) 21 ms behind and 50 ppm
    slow; each camera with its own device clock, all exposing at the same instants 5 ms apart and delivering 3 ms
    after. The receiver's corrected host times put the three cameras' frames of each instant in one set (skew
    within the clock estimates' stated bounds, far below the tolerance of half a period); the node times as
    sent would not: 58 ms apart, 11.6 periods, they put node a's frames with node b's of 12 periods later (2 ms
    apart, within the tolerance)."""
    receiver, intake, _, ctx = central
    clocks = {
        "a": NodeClock(offset_ns=OFFSET_NS, drift_ppm=DRIFT_PPM),
        "b": NodeClock(offset_ns=-21_000_000, drift_ppm=-50.0),
    }
    cameras = {"a": ("c1", "c2"), "b": ("c1",)}
    t_start = time.monotonic_ns()
    links = {name: _node(receiver, ctx, name, cameras[name], clock=clocks[name], queue=200) for name in clocks}
    period_ns, count, tolerance_ms = 5_000_000, 60, 2.5
    device_origin = {("a", "c1"): 7 * 10**9, ("a", "c2"): 123_456_789, ("b", "c1"): 4 * 10**12}
    try:
        _until(lambda: all(receiver.nodes[name].clock.exchanges >= 5 for name in clocks))
        t0 = time.monotonic_ns()
        sent, bounds = [], []  # (the estimates' stated bounds while the frames were converted)
        for k in range(count):
            bounds += [receiver.nodes[name].clock.estimate.uncertainty_ns for name in clocks]
            delivered_ns = t0 + k * period_ns + 3_000_000
            time.sleep(max(0.0, (delivered_ns - time.monotonic_ns()) / 1e9))  # in real time, as cameras deliver
            for name, (link, _) in links.items():
                for camera in cameras[name]:
                    c = dataclasses.replace(
                        _centroids(camera, k, delivered_ns),  # (the link reads it on its clock)
                        t_device_ns=device_origin[name, camera] + k * period_ns,
                    )
                    assert link.offer(c)
                    central_id = receiver.nodes[name].cameras[camera]
                    sent.append(dataclasses.replace(c, camera_id=central_id, t_host_ns=clocks[name].of(c.t_host_ns)))
        _until(lambda: len(intake.offered) == 3 * count)
        bounds += [receiver.nodes[name].clock.estimate.uncertainty_ns for name in clocks]
        # Each camera's time is off by its clock's stated bound, and by the drift its estimate does not know yet
        # (none before the exchanges span a second): the two nodes' drifts apart, over the time since the first.
        drifts_apart = sum(abs(clock.drift_ppm) for clock in clocks.values()) * 1e-6
        slack_ns = 2 * max(bounds) + drifts_apart * (time.monotonic_ns() - t_start) + 1000
    finally:
        for _, stop in links.values():
            stop()
    sets = _assembled(intake.offered, tolerance_ms)
    assert len(sets) == count and all(fs.complete for fs in sets), [fs.present for fs in sets]
    for fs in sets:
        assert len({c.frame_id for c in fs.centroids}) == 1, [c.frame_id for c in fs.centroids]
        assert fs.skew_ns <= slack_ns, (fs.skew_ns, slack_ns)
    mixed = [
        fs for fs in _assembled(sent, tolerance_ms) if len({c.frame_id for c in fs.centroids if c is not None}) > 1
    ]
    assert len(mixed) > count // 2, len(mixed)  # (the 48 instants that both nodes' raw times cover)
