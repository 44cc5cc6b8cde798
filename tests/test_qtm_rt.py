"""The QTM RT server (``mocapd qtm-rt``) against the real clients: Qualisys's own Python SDK (``qtm-rt``) and
libmotioncapture's Python binding (``motioncapture``, its ``qualisys`` backend, which the ROS 2 drivers use), on
127.0.0.1, beside a real ``mocapd run --sim``: what they receive is what the daemon's ZeroMQ messages say for the
same frame, to float32's rounding."""

from __future__ import annotations

import asyncio
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import qtm_rt
from bridge_support import BridgeProcess, Recorder
from daemon_support import SMALL, SYNC, DaemonProcess

F32 = np.finfo(np.float32).eps / 2
"""A float64 rounded to float32 moves by at most this times its magnitude (round to nearest)."""
STREAM_S = 5.0
READY = r"qtm-rt bound to (\S+):(\d+)"


def close_f32(received, sent) -> np.ndarray:
    """Whether each received float32 is the float64 ``sent`` rounded (NaN where ``sent`` is None or NaN)."""
    sent = np.array(sent, dtype=float)
    received = np.array(received, dtype=float)
    tol = F32 * np.abs(sent) + 1e-300
    return np.where(np.isnan(sent), np.isnan(received), np.abs(received - sent) <= tol)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("qtm_rt")
    with DaemonProcess(tmp, scenario=SMALL, extra=SYNC) as daemon:
        with BridgeProcess("qtm-rt", daemon, "--port", "0", ready=READY) as bridge:
            bridge.wait_for("description: ")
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
        sent = [m.xyz_mm if m.xyz_mm is not None else [np.nan] * 3 for m in markers.labelled.values()]
        assert close_f32([(q.x, q.y, q.z) for q in points], sent).all(), p.framenumber
        _, bodies = p.get_6d()
        assert len(bodies) == len(pose.segments)
        for (position, rotation), segment in zip(bodies, pose.segments.values()):
            origin = segment.origin_mm if segment.tracked else [np.nan] * 3
            R = np.array(segment.R if segment.tracked else np.full((3, 3), np.nan))
            assert close_f32(tuple(position), origin).all()
            # QTM's matrix takes the body's coordinates to the global ones (mocapd's Rᵀ), column by column
            assert close_f32(np.array(rotation.matrix).reshape(3, 3).T, R.T).all()
