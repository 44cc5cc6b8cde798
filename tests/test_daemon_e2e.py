"""End to end: ``mocapd run --sim`` in its own process, real sockets, a subscriber that checks every message against
the schemas, and the poses against the simulator's ground truth; then the faults a lab meets (a camera that goes
and comes back, a garbled or stalling trigger line, a subscriber that never reads) and the signals."""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import zmq

from daemon_support import DaemonProcess, collect, pose_errors

pytestmark = pytest.mark.slow

RATE_HZ = 25.0
EXPOSURE_US = 500.0


@pytest.fixture
def ctx():
    context = zmq.Context()
    yield context
    context.destroy(linger=0)


def _poses(n: int):
    return lambda got: len(got[b"pose"]) >= n


def test_the_sim_daemon_streams_poses_that_match_the_ground_truth(tmp_path, ctx):
    """Every message fits its schema; pose frames are contiguous, no camera drops a frame, and the walking
    subject's segments agree with the truth (daemon_support.model_truth): orientation RMS <= 0.5 deg, origin RMS
    <= 2 mm."""
    with DaemonProcess(tmp_path, rate_hz=RATE_HZ) as daemon:
        got = collect(ctx, daemon.endpoints["publish"], until=_poses(int(6 * RATE_HZ)), timeout_s=90)
        status = daemon.request(ctx, "status")
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    poses = got[b"pose"]
    frames = [p["frame"] for p in poses]
    gaps = sorted(set(range(frames[0], frames[-1] + 1)) - set(frames))
    assert not gaps, f"pose frames missing: {gaps[:20]}; stages: {status.result['stages']}"
    assert [p["trigger_index"] for p in poses] == [p["frame"] + poses[0]["trigger_index"] - frames[0]
                                                    for p in poses]
    angle, origin = pose_errors(daemon.world(), poses, exposure_us=EXPOSURE_US)
    walking = [p for p in poses if p["t_board_us"] / 1e6 >= 3.0]
    tracked = len(angle) / (len(walking) * len(poses[0]["segments"]))
    print(f"\n{len(poses)} poses, {tracked:.1%} of segments tracked: orientation RMS {np.sqrt(np.mean(angle ** 2)):.3f} "
          f"deg (max {angle.max():.3f}), origin RMS {np.sqrt(np.mean(origin ** 2)):.3f} mm (max {origin.max():.3f})")
    for p in poses:
        assert all(c["present"] and c["dropped"] == 0 and c["out_of_sync"] == 0 for c in p["cameras"].values()), p
        assert p["t_trigger_ns"] <= p["t_complete_ns"] <= p["t_publish_ns"]
    assert status.ok and all(s["dropped"] == 0 for s in status.result["stages"].values()), status
    assert got[b"description"] and got[b"status"] and len(got[b"markers"]) >= len(poses)
    assert tracked > 0.99
    assert np.sqrt(np.mean(angle ** 2)) <= 0.5
    assert np.sqrt(np.mean(origin ** 2)) <= 2.0
