"""The QTM RT server in this process, fed frames of a rig that is not the simulator's (other marker and body names,
random rotations, markers and bodies missing), read by Qualisys's Python SDK (``qtm-rt``): every component's
layout, the parameters of both 6D layouts, the Euler angles' convention and the events."""

from __future__ import annotations

import asyncio
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import qtm_rt
from scipy.spatial.transform import Rotation

from mocapd.daemon.bridges.feed import Frame
from mocapd.daemon.bridges.qtm_rt import packets
from mocapd.daemon.bridges.qtm_rt.server import Server
from mocapd.daemon.client import Description, SegmentInfo, Status

F32 = np.finfo(np.float32).eps / 2
MARKERS = ("tip", "Wand 2", "wand<3>", "elbow")
BODIES = (("wand", None), ("probe-R", "right"), ("forearm_L", "left"))
ANGLE_TOL_DEG = 1e-3
"""6DEuler angles in float32, computed from float64 rotations: near gimbal lock they lose digits; a rotation rebuilt
from them agrees with the sent one to this (degrees, as an angle) in these tests' rotations."""


def description() -> Description:
    return Description(
        "lab-wand", tuple(SegmentInfo(n, None, side) for n, side in BODIES), (), MARKERS, ("c1",),
        ("flexion", "adduction", "rotation"), None, {},
    )  # fmt: skip


def frame(number: int, rng: np.random.Generator, *, recording: bool = False, mode: str = "live") -> Frame:
    R = Rotation.random(len(BODIES), random_state=rng).as_matrix().transpose(0, 2, 1)  # mocapd's R: rows the axes
    origin = rng.uniform(-2000, 2000, (len(BODIES), 3))
    origin[2], R[2] = np.nan, np.nan  # the third body not tracked
    markers = rng.uniform(-1500, 1500, (len(MARKERS), 3))
    markers[1] = np.nan  # a marker not seen
    unlabelled = rng.uniform(-1000, 1000, (3, 3))
    return Frame(
        frame=number, t_trigger_ns=10**12 + number * 5_000_000, mode=mode, recording=recording,
        marker_names=MARKERS, markers_mm=markers, marker_residual_mm=rng.uniform(0, 2, len(MARKERS)),
        unlabelled_mm=unlabelled, unlabelled_residual_mm=rng.uniform(0, 2, 3),
        segment_names=tuple(n for n, _ in BODIES), origin_mm=origin, R=R,
        quaternion_wxyz=np.zeros((len(BODIES), 4)), segment_residual_mm=np.array([0.5, 0.7, np.nan]),
        joint_names=(), angles_deg=np.zeros((0, 3)),
    )  # fmt: skip


def status(jobs: list[tuple[int, str, str]]) -> Status:
    """A ``status`` with only the jobs ``(id, kind, state)`` in it."""
    raw = {"jobs": [{"id": i, "kind": kind, "state": state} for i, kind, state in jobs]}
    return Status(0, None, "live", False, 200.0, 0, None, None, None, None, raw)


def close_f32(received, sent) -> bool:
    sent, received = np.asarray(sent, float), np.asarray(received, float)
    ok = np.where(np.isnan(sent), np.isnan(received), np.abs(received - sent) <= F32 * np.abs(sent) + 1e-300)
    return bool(ok.all())


async def _session(version: str):
    server = Server(rate_hz=200.0, max_clients=4, send_buffer_bytes=1 << 20, software="mocapd test")
    _, port = await server.start("127.0.0.1", 0)
    rng = np.random.default_rng(7)
    server.on_description(description())
    events = []
    connection = await qtm_rt.connect("127.0.0.1", port=port, version=version, on_event=events.append)
    try:
        with pytest.raises(qtm_rt.QRTCommandException, match="no frame yet"):
            await connection.get_current_frame(["3d"])
        sent = frame(40, rng)
        server.on_frame(sent)
        xml = {g: ET.fromstring(await connection.get_parameters([g])) for g in ("general", "3d", "6d")}
        got = await connection.get_current_frame(list(packets.NAMES))
        server.on_frame(frame(41, rng, recording=True))
        server.on_frame(frame(42, rng, recording=False))
        server.on_frame(frame(0, rng, mode="replay"))  # the daemon again, replaying
        server.on_status(status([(1, "load-calibration", "done"), (2, "calibrate-wand", "running")]))  # before
        server.on_status(status([(2, "calibrate-wand", "done"), (3, "load-subject", "done")]))
        await asyncio.sleep(0.2)
        return sent, xml, got, events
    finally:
        connection.disconnect()
        await server.close()


@pytest.mark.parametrize("version", ["1.25", "1.19"])
def test_every_component_and_the_parameters_of_another_rig_reach_the_sdk(version):
    sent, xml, got, events = asyncio.run(_session(version))
    assert float(xml["general"].findtext("General/Frequency")) == 200.0
    assert [e.text for e in xml["3d"].findall("The_3D/Label/Name")] == list(MARKERS)
    bodies = xml["6d"].findall("The_6D/Body")
    assert [b.findtext("Name") for b in bodies] == [n for n, _ in BODIES]
    if version == "1.25":
        colours = [tuple(int(b.find("Color").get(k)) for k in "RGB") for b in bodies]
    else:
        assert int(xml["6d"].findtext("The_6D/Bodies")) == len(BODIES)
        colours = [(c & 255, c >> 8 & 255, c >> 16 & 255) for c in (int(b.findtext("RGBColor")) for b in bodies)]
    assert colours[1][0] > colours[1][2] and colours[2][2] > colours[2][0]  # right red, left blue
    assert got.framenumber == 40 and got.timestamp == sent.t_trigger_ns // 1000
    _, markers = got.get_3d_markers()
    assert close_f32([tuple(m) for m in markers], sent.markers_mm)
    _, res = got.get_3d_markers_residual()
    assert close_f32([m.residual for m in res], np.where(np.isnan(sent.markers_mm[:, 0]), -1, sent.marker_residual_mm))
    _, free = got.get_3d_markers_no_label()
    assert [m.id for m in free] == [0, 1, 2] and close_f32([(m.x, m.y, m.z) for m in free], sent.unlabelled_mm)
    _, free_res = got.get_3d_markers_no_label_residual()
    assert close_f32([m.residual for m in free_res], sent.unlabelled_residual_mm)
    _, six = got.get_6d()
    for (position, rotation), origin, R in zip(six, sent.origin_mm, sent.R):
        assert close_f32(tuple(position), origin)
        # P_global = R_qtm P_local + origin, R_qtm column by column: mocapd's Rᵀ
        assert close_f32(np.array(rotation.matrix).reshape(3, 3).T, R.T)
    _, six_res = got.get_6d_residual()
    assert close_f32([r.residual for _, _, r in six_res], sent.segment_residual_mm)
    _, euler = got.get_6d_euler()
    for (position, angles), R in zip(euler, sent.R):
        a = np.array(tuple(angles))
        if np.isnan(R).any():
            assert np.isnan(a).all()
            continue
        rebuilt = Rotation.from_euler("XYZ", a, degrees=True)  # Rx(a1) Ry(a2) Rz(a3): roll, pitch, yaw
        assert (rebuilt.inv() * Rotation.from_matrix(R.T)).magnitude() <= np.radians(ANGLE_TOL_DEG)
    _, euler_res = got.get_6d_euler_residual()
    assert close_f32([r.residual for _, _, r in euler_res], sent.segment_residual_mm)
    E = qtm_rt.QRTEvent
    # the wand calibration done after the server's first status is a change of the camera settings; the load
    # done before it, and a subject loaded, are not
    expected = [E.EventConnected, E.EventCaptureStarted, E.EventCaptureStopped, E.EventConnected,
                E.EventRTfromFileStarted, E.EventCameraSettingsChanged, E.EventQTMShuttingDown]  # fmt: skip
    assert len(events) >= 6 and events == expected[: len(events)], events


def _frame_number(packet: bytes) -> int:
    return packets.DATA_HEADER.unpack_from(packet, packets.HEADER.size)[1]


async def _rates() -> dict[str, list[int]]:
    """The frame numbers a client receives for each kind of ``StreamFrames``, at 200 Hz (TCP, and UDP)."""
    import socket

    server = Server(rate_hz=200.0, max_clients=4, send_buffer_bytes=1 << 20, software="mocapd test")
    _, port = await server.start("127.0.0.1", 0)
    server.on_description(description())
    rng = np.random.default_rng(3)
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.bind(("127.0.0.1", 0))
    udp.settimeout(2.0)
    got = {}
    try:
        for rate in ("AllFrames", "Frequency:50", "FrequencyDivisor:3", "UDP"):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            await reader.readexactly(8 + len(b"QTM RT Interface connected\0"))
            target = f"AllFrames UDP:{udp.getsockname()[1]}" if rate == "UDP" else rate
            writer.write(packets.command(f"StreamFrames {target} 3D 6D"))
            await writer.drain()
            await asyncio.sleep(0.1)
            for n in range(12):
                server.on_frame(frame(n, rng))
            await asyncio.sleep(0.1)
            numbers = []
            if rate == "UDP":
                numbers = [_frame_number(udp.recv(65536)) for _ in range(12)]
            else:
                while True:
                    try:
                        size, kind = packets.HEADER.unpack(await asyncio.wait_for(reader.readexactly(8), 0.3))
                    except TimeoutError:
                        break
                    body = await reader.readexactly(size - 8)
                    if kind == packets.PacketType.DATA:  # not the events (Connected, at the first frame)
                        numbers.append(_frame_number(packets.HEADER.pack(size, kind) + body))
            got[rate] = numbers
            writer.close()
    finally:
        udp.close()
        await server.close()
    return got


def test_the_stream_rates_and_udp_send_the_frames_they_name():
    got = asyncio.run(_rates())
    assert got["AllFrames"] == list(range(12))
    assert got["Frequency:50"] == [0, 4, 8]  # 200 Hz / 50 Hz: every 4th frame
    assert got["FrequencyDivisor:3"] == [0, 3, 6, 9]
    assert got["UDP"] == list(range(12))
