"""End to end: ``mocapd run --sim`` in its own process, real sockets, a subscriber that checks every message against
the schemas, and the poses against the simulator's ground truth; then the faults a lab meets (a camera that goes
and comes back, a subscriber that never reads) and the signals. (The trigger's faults are in test_runtime.py,
where the frame sets can be checked against what really exposed each frame.)"""

from __future__ import annotations

import os
import signal
import stat
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from daemon_support import RATE_HZ, SMALL, DaemonProcess, collect, pose_errors

from mocapd.daemon.wire import token_file

pytestmark = pytest.mark.slow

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
    with DaemonProcess(tmp_path) as daemon:
        got = collect(ctx, daemon.endpoints["publish"], until=_poses(int(6 * RATE_HZ)), timeout_s=90)
        status = daemon.request(ctx, "status")
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    poses = got[b"pose"]
    frames = [p["frame"] for p in poses]
    gaps = sorted(set(range(frames[0], frames[-1] + 1)) - set(frames))
    assert not gaps, f"pose frames missing: {gaps[:20]}; stages: {status.result['stages']}"
    assert [p["trigger_index"] for p in poses] == [p["frame"] + poses[0]["trigger_index"] - frames[0] for p in poses]
    angle, origin = pose_errors(daemon.world(), poses, exposure_us=EXPOSURE_US)
    walking = [p for p in poses if p["t_board_us"] / 1e6 >= 3.0]
    tracked = len(angle) / (len(walking) * len(poses[0]["segments"]))
    print(
        f"\n{len(poses)} poses, {tracked:.1%} of segments tracked: orientation RMS {np.sqrt(np.mean(angle**2)):.3f} "
        f"deg (max {angle.max():.3f}), origin RMS {np.sqrt(np.mean(origin**2)):.3f} mm (max {origin.max():.3f})"
    )
    for p in poses:
        assert all(c["present"] and c["dropped"] == 0 and c["out_of_sync"] == 0 for c in p["cameras"].values()), p
        assert p["t_trigger_ns"] <= p["t_complete_ns"] <= p["t_publish_ns"]
    assert status.ok and all(s["dropped"] == 0 for s in status.result["stages"].values()), status
    assert got[b"description"] and got[b"status"] and len(got[b"markers"]) >= len(poses)
    identification = status.result["identification"]  # the static capture's labels, tracked since
    assert identification["identified"] and identification["source"] == "static", identification
    swaps = identification["swaps"]
    assert swaps["detected"] == swaps["corrected"] + swaps["dropped"]
    sources = [{m["source"] for m in markers["labelled"]} - {None} for markers in got[b"markers"]]
    first = next(k for k, s in enumerate(sources) if s)
    assert sources[first] == {"static"} and {"static"} not in sources[first + 1 :]
    assert tracked > 0.99
    assert np.sqrt(np.mean(angle**2)) <= 0.5
    assert np.sqrt(np.mean(origin**2)) <= 2.0


def _status(daemon: DaemonProcess, ctx) -> dict:
    reply = daemon.request(ctx, "status")
    assert reply.ok, reply
    return reply.result


def _until_status(daemon: DaemonProcess, ctx, predicate, *, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = _status(daemon, ctx)
        if predicate(status):
            return status
        time.sleep(0.2)
    raise AssertionError(f"status never became as expected within {timeout_s} s: {status}\n{daemon.log()}")


def test_a_camera_that_vanishes_is_reported_lost_and_taken_back(tmp_path, ctx):
    scenario = SMALL + '[[faults]]\ncamera = "cam3"\nvanish_at_s = 4.0\nvanish_for_s = 1.5\n'
    with DaemonProcess(tmp_path, scenario=scenario, rate_hz=RATE_HZ) as daemon:
        lost = _until_status(daemon, ctx, lambda s: not s["cameras"]["cam3"]["connected"], timeout_s=60)
        assert lost["stages"]["capture.cam3"]["errors"] == 1
        poses = collect(ctx, daemon.endpoints["publish"], until=_poses(int(RATE_HZ)), timeout_s=30)[b"pose"]
        gone = [p for p in poses if 4.1 <= p["t_board_us"] / 1e6 < 5.4]  # exposed while cam3 was away
        assert gone and all(not p["cameras"]["cam3"]["present"] for p in gone)
        _until_status(daemon, ctx, lambda s: s["cameras"]["cam3"]["connected"], timeout_s=30)
        got = collect(ctx, daemon.endpoints["publish"], until=_poses(int(RATE_HZ)), timeout_s=30)
        back = _status(daemon, ctx)
        assert daemon.stop() == 0, daemon.log()
    assert "cam3: lost" in daemon.log() and "cam3: camera open again" in daemon.log()
    assert back["cameras"]["cam3"]["anchors"] == 2
    assert sum(p["cameras"]["cam3"]["present"] for p in got[b"pose"]) > 0.5 * len(got[b"pose"])


def test_a_subscriber_that_never_reads_does_not_slow_capture(tmp_path, ctx):
    with DaemonProcess(tmp_path, scenario=SMALL, rate_hz=RATE_HZ) as daemon:
        idle = ctx.socket(zmq.SUB)
        idle.setsockopt(zmq.RCVHWM, 10)
        idle.setsockopt(zmq.SUBSCRIBE, b"")
        idle.connect(daemon.endpoints["publish"])
        before = _status(daemon, ctx)
        time.sleep(6.0)
        got = collect(ctx, daemon.endpoints["publish"], until=_poses(int(2 * RATE_HZ)), timeout_s=30)
        after = _status(daemon, ctx)
        idle.close()
        assert daemon.stop() == 0, daemon.log()
    frames = [p["frame"] for p in got[b"pose"]]
    assert frames == list(range(frames[0], frames[0] + len(frames)))
    pulses = after["trigger"]["pulses"] - before["trigger"]["pulses"]
    processed = after["stages"]["processing"]["processed"] - before["stages"]["processing"]["processed"]
    assert pulses > 6 * RATE_HZ and processed >= pulses - RATE_HZ  # kept up, but for what was still in flight
    stages = after["stages"]
    assert stages["publish"]["dropped"] == stages["inbox"]["dropped"] == stages["processing"]["dropped"] == 0


def test_sighup_reloads_and_ctrl_c_stops_cleanly(tmp_path, ctx):
    with DaemonProcess(tmp_path, scenario=SMALL, rate_hz=RATE_HZ) as daemon:
        collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"markers"]) >= 10, timeout_s=60)
        daemon.process.send_signal(signal.SIGHUP)
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"markers"]) >= 25, timeout_s=30)
        assert daemon.process.poll() is None and got[b"markers"]
        workers = [
            int(pid)
            for task in Path(f"/proc/{daemon.process.pid}/task").iterdir()
            for pid in (task / "children").read_text().split()
        ]
        assert len(workers) == 3  # two render workers, one processing
        for pid in workers:  # Ctrl-C reaches them too: they wait
            os.kill(pid, signal.SIGINT)  # for the daemon to stop them
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"markers"]) >= 10, timeout_s=30)
        assert got[b"markers"] and all(Path(f"/proc/{pid}").exists() for pid in workers)
        assert daemon.stop(signal.SIGINT, group=True) == 0
    assert "SIGHUP: loading the calibration and the subject again" in daemon.log()
    assert "stopped" in daemon.log_lines[-1]
    assert not [line for line in daemon.log_lines if "has gone" in line or "lost:" in line], daemon.log()


def test_act_commands_need_the_token_of_the_file_the_daemon_writes_and_removes(tmp_path, ctx):
    """The token file is there, mode 0640, while the daemon runs, and gone after it stops; record-start and shutdown
    without the token, or with another, are refused and nothing happens (no session, the daemon stays up); status
    needs none; the refusals are counted. A session named ``..`` is refused even with the token."""
    with DaemonProcess(tmp_path, scenario=SMALL, rate_hz=RATE_HZ) as daemon:
        path = daemon.token_path
        assert stat.S_IMODE(path.stat().st_mode) == 0o640 and path.name == "lab-control.secret"
        token = token_file.read(path)
        assert len(token) == 43 and f"control token in {path}" in daemon.log()
        for cmd, args in (("record-start", {"name": "intruder-1"}), ("shutdown", None)):
            for wrong in (None, token[:-1] + ("A" if token[-1] != "A" else "B")):
                reply = daemon.request(ctx, cmd, args, token=wrong)
                assert (reply.ok, reply.code) == (False, "unauthorized"), reply
                assert reply.message.startswith(f"{cmd} acts on the daemon") and str(path) in reply.message
        time.sleep(0.5)
        status = _status(daemon, ctx)
        assert daemon.process.poll() is None and not status["recording"]
        assert status["stages"]["control"]["unauthorized"] == 4 and status["stages"]["control"]["requests"] >= 5
        assert not Path("sessions", "intruder-1").exists()  # record.directory: its default
        for name in ("..", "."):  # with the token: still one folder in it
            reply = daemon.request(ctx, "record-start", {"name": name})
            assert (reply.ok, reply.code) == (False, "failed") and "is not a session name" in reply.message, reply
        assert daemon.request(ctx, "shutdown", token=token).ok
        assert daemon.process.wait(30) == 0, daemon.log()
    assert not path.exists() and list(tmp_path.glob(".lab-control.secret.*")) == []
