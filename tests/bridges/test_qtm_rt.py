"""The QTM RT server (``mocapd qtm-rt``) against the real clients: Qualisys's own Python SDK (``qtm-rt``) and
libmotioncapture's Python binding (``motioncapture``, its ``qualisys`` backend, which the ROS 2 drivers use), on
127.0.0.1, beside a real ``mocapd run --sim``: what they receive is what the daemon's ZeroMQ messages say for the
same frame, to float32's rounding."""

from __future__ import annotations

import asyncio
import socket
import struct
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import qtm_rt
from bridge_support import BridgeProcess, Recorder
from daemon_support import SMALL, SYNC, DaemonProcess

from mocapd.daemon.bridges.qtm_rt import packets

F32 = np.finfo(np.float32).eps / 2
"""A float64 rounded to float32 moves by at most this times its magnitude (round to nearest)."""
STREAM_S = 5.0
READY = r"qtm-rt bound to (\S+):(\d+)"
SEND_BUFFER_KIB = 16
"""The bridge drops a client that leaves this much unread: small, so that one that never reads is dropped within
the test (a few seconds of 3D and 6D at 20 Hz)."""


def close_f32(received, sent) -> np.ndarray:
    """Whether each received float32 is the float64 ``sent`` rounded (NaN where ``sent`` is None or NaN)."""
    sent = np.array(sent, dtype=float)
    received = np.array(received, dtype=float)
    tol = F32 * np.abs(sent) + 1e-300
    return np.where(np.isnan(sent), np.isnan(received), np.abs(received - sent) <= tol)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("qtm_rt")
    extra = SYNC + f'[qtm_rt]\nsend_buffer_kib = {SEND_BUFFER_KIB}\n[record]\ndirectory = "{tmp}"\n'
    with DaemonProcess(tmp, scenario=SMALL, extra=extra) as daemon:
        with BridgeProcess("qtm-rt", daemon, "--port", "0", ready=READY) as bridge:
            bridge.wait_for("event CONNECTED")  # the description came, then a frame
            yield daemon, bridge, int(bridge.ready.group(2))


async def _stream_with_sdk(port: int, components: list[str], seconds: float):
    connection = await qtm_rt.connect("127.0.0.1", port=port, version="1.25")
    assert connection is not None, "qtm_rt could not connect"
    params = {g: ET.fromstring(await connection.get_parameters([g])) for g in ("general", "3d", "6d")}
    state = await connection.get_state()
    got = []

    def on_packet(p):
        got.append((time.monotonic_ns(), p))

    await connection.stream_frames(components=components, on_packet=on_packet)
    await asyncio.sleep(seconds)
    await connection.stream_frames_stop()
    connection.disconnect()
    return params, state, got


def test_the_qualisys_sdk_reads_the_parameters_and_every_frame_as_zeromq_has_it(rig):
    daemon, bridge, port = rig
    recorder = Recorder(daemon.endpoints["publish"]).start()
    try:
        params, state, got = asyncio.run(_stream_with_sdk(port, ["3d", "6d"], STREAM_S))
        time.sleep(0.3)
    finally:
        recorder.stop()
    d = recorder.description
    assert [e.text for e in params["3d"].findall("The_3D/Label/Name")] == list(d.markers)
    assert [e.text for e in params["6d"].findall("The_6D/Body/Name")] == [s.name for s in d.segments]
    assert float(params["general"].find("General/Frequency").text) == 20.0
    assert state == qtm_rt.QRTEvent.EventConnected
    frames = [p.framenumber for _, p in got]
    assert len(frames) >= 0.8 * STREAM_S * 20, f"{len(frames)} frames in {STREAM_S} s"
    assert frames == list(range(frames[0], frames[0] + len(frames))), "frames missing or out of order"
    for _, p in got:
        pose, markers = recorder.poses[p.framenumber], recorder.markers[p.framenumber]
        assert p.timestamp == pose.t_trigger_ns // 1000
        _, points = p.get_3d_markers()
        # by the description's names: before the subject is identified a frame has none (all NaN here)
        sent = [getattr(markers.labelled.get(n), "xyz_mm", None) or [np.nan] * 3 for n in d.markers]
        assert close_f32([(q.x, q.y, q.z) for q in points], sent).all(), p.framenumber
        _, bodies = p.get_6d()
        assert len(bodies) == len(d.segments)
        for (position, rotation), info in zip(bodies, d.segments):
            segment = pose.segments.get(info.name)
            tracked = segment is not None and segment.tracked
            origin = segment.origin_mm if tracked else [np.nan] * 3
            R = np.array(segment.R if tracked else np.full((3, 3), np.nan))
            assert close_f32(tuple(position), origin).all()
            # QTM's matrix takes the body's coordinates to the global ones (mocapd's Rᵀ), column by column
            assert close_f32(np.array(rotation.matrix).reshape(3, 3).T, R.T).all()


QUATERNION_TOL = 64 * np.finfo(np.float32).eps
"""libmotioncapture turns the ``6DEuler`` angles (float32 degrees, each off by at most 180 · 2⁻²⁴ degrees, about
2e-7 rad) into a quaternion in float32 arithmetic (some twenty operations of one float32 rounding each): its
components are within this of the daemon's."""


def test_libmotioncapture_gets_the_rigid_bodies_by_name_with_the_daemons_poses(rig):
    import motioncapture

    daemon, bridge, port = rig
    recorder = Recorder(daemon.endpoints["publish"]).start()
    try:
        time.sleep(0.3)
        # libmotioncapture (its C++ SDK) connects to the port after the one it is given: QTM's base port + 1 is
        # its little-endian port; it streams 6DEuler and 3DNoLabels over UDP to its port 6734
        mc = motioncapture.connect("qualisys", {"hostname": "127.0.0.1", "port": str(port - 1)})
        got = []
        for _ in range(10):
            mc.waitForNextFrame()
            bodies = {}
            for name, b in mc.rigidBodies.items():
                q = b.rotation  # a view into b: read while b lives
                bodies[name] = (np.array(b.position), np.array([q.w, q.x, q.y, q.z]))
            got.append(bodies)
        del mc
        time.sleep(0.3)
    finally:
        recorder.stop()
    poses = list(recorder.poses.values())
    names = [s.name for s in recorder.description.segments]
    for bodies in got:
        tracked = [n for n in names if n in bodies]
        assert tracked, "no rigid body arrived"
        assert set(bodies) <= set(names)
        # the frame is the one whose segment origins these are (libmotioncapture gives no frame number)
        name = tracked[0]
        pose = min(poses, key=lambda p: np.inf if not p.segments[name].tracked else
                   np.abs(np.array(p.segments[name].origin_mm) / 1000 - bodies[name][0]).max())  # fmt: skip
        for n in names:
            segment = pose.segments[n]
            assert (n in bodies) == segment.tracked, n
            if n not in bodies:
                continue
            position, q = bodies[n]
            origin_m = np.array(segment.origin_mm) / 1000
            assert np.abs(position - origin_m).max() <= 2 * F32 * np.abs(origin_m).max(), n
            wxyz = np.array(pose.raw["segments"][names.index(n)]["quaternion_wxyz"])
            got_q = q * np.sign(q[0] or 1.0)
            assert np.abs(got_q - wxyz * np.sign(wxyz[0] or 1.0)).max() <= QUATERNION_TOL, (n, got_q, wxyz)


def _raw(port: int, *, rcvbuf: int | None = None) -> socket.socket:
    """A plain TCP client of the bridge, past its welcome packet."""
    s = socket.socket()
    if rcvbuf is not None:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(5.0)
    s.connect(("127.0.0.1", port))
    assert _read_packet(s) == (packets.PacketType.COMMAND, b"QTM RT Interface connected\0")
    return s


def _read_packet(s: socket.socket) -> tuple[int, bytes]:
    def exactly(n):
        out = b""
        while len(out) < n:
            chunk = s.recv(n - len(out))
            if not chunk:
                raise ConnectionError("closed")
            out += chunk
        return out

    size, kind = struct.unpack("<II", exactly(8))
    return kind, exactly(size - 8)


def _command(s: socket.socket, text: str) -> tuple[int, bytes]:
    s.sendall(packets.command(text))
    return _read_packet(s)


def _daemon_figures(daemon) -> dict:
    from mocapd.daemon.client import Control

    with Control(daemon.endpoints["control"]) as control:
        raw = control.status().raw
    stages = raw["stages"]
    return {
        "processing.dropped": stages["processing"]["dropped"],
        "processing.errors": stages["processing"]["errors"],
        "publish.dropped": stages["publish"]["dropped"],
        "cameras.dropped": sum(c["dropped"] for c in raw["cameras"].values()),
    }


def test_bad_clients_get_the_protocols_error_or_are_dropped_and_the_daemon_does_not_notice(rig):
    daemon, bridge, port = rig
    before = _daemon_figures(daemon)
    # an unknown command, one mocapd does not take, a component it has no data for: error packets, and it goes on
    s = _raw(port)
    for text, error in (
        ("Fly me to the moon", b"unknown command"),
        ("TakeControl secret", b"not supported by mocapd"),
        ("GetCurrentFrame Analog", b"mocapd has no 'Analog'"),
        ("StreamFrames Frequency:0 3D", b"whole number"),
        ("StreamFrames AllFrames UDP:10.1.2.3:6734 3D", b"only to the client's own address"),
        ("GetParameters Force", b"mocapd has no 'force'"),
    ):
        kind, body = _command(s, text)
        assert kind == packets.PacketType.ERROR and error in body, (text, body)
    assert _command(s, "Version 1.19") == (packets.PacketType.COMMAND, b"Version set to 1.19\0")
    s.sendall(packets.packet(packets.PacketType.XML, b"<QTM_Settings/>\0"))
    assert _read_packet(s)[0] == packets.PacketType.ERROR
    # garbage where a header should be: an error packet, and the connection closed (it can no longer be framed)
    s.sendall(b"\xde\xad\xbe\xef" * 4)
    kind, body = _read_packet(s)
    assert kind == packets.PacketType.ERROR and b"packet size" in body
    assert s.recv(1) == b""
    s.close()
    # a client that streams and never reads is dropped; one that reads meanwhile misses nothing; 20 at once are served
    lazy = _raw(port, rcvbuf=4096)
    lazy.sendall(packets.command("StreamFrames AllFrames 3D 6D 3DRes 6DRes"))

    async def many():
        conns = [await qtm_rt.connect("127.0.0.1", port=port) for _ in range(20)]
        assert all(c is not None for c in conns)
        frames = await asyncio.gather(*(c.get_current_frame(["3d", "6d"]) for c in conns))
        for c in conns:
            c.disconnect()
        return frames

    frames = asyncio.run(many())
    assert all(len(f.get_3d_markers()[1]) == len(frames[0].get_3d_markers()[1]) > 0 for f in frames)
    _, _, got = asyncio.run(_stream_with_sdk(port, ["3d", "6d"], 3.0))
    numbers = [p.framenumber for _, p in got]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
    bridge.wait_for("does not read what it streams", timeout_s=20)
    lazy.close()
    assert bridge.process.poll() is None
    assert _daemon_figures(daemon) == before


async def _events_while_recording(daemon, port: int) -> list:
    from mocapd.daemon.client import Control

    events = []
    connection = await qtm_rt.connect("127.0.0.1", port=port, on_event=events.append)
    with Control(daemon.endpoints["control"], token_files=(daemon.token_path,)) as control:
        control.record_start("qtm-events")
        await connection.await_event(qtm_rt.QRTEvent.EventCaptureStarted, timeout=10)
        assert await connection.get_state() == qtm_rt.QRTEvent.EventCaptureStarted
        control.record_stop()
        await connection.await_event(qtm_rt.QRTEvent.EventCaptureStopped, timeout=10)
    connection.disconnect()
    return events


def test_recording_in_mocapd_is_a_capture_started_then_stopped_for_the_clients(rig):
    daemon, _, port = rig
    events = asyncio.run(_events_while_recording(daemon, port))
    E = qtm_rt.QRTEvent
    # GetState's answer is an event packet too, which the SDK hands its callback as well: CaptureStarted twice
    capture = [e for e in events if e in (E.EventCaptureStarted, E.EventCaptureStopped)]
    assert capture == [E.EventCaptureStarted, E.EventCaptureStarted, E.EventCaptureStopped]
