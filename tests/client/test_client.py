"""The client library (mocapd.daemon.client): a Subscriber against our own publisher on loopback (typed messages,
the frames it missed, its timeout, messages of another marker set, malformed ones), a Control against a control
server with a fake daemon (each command, the refusals, jobs), and both against a real ``mocapd run --sim``, with
the README's example."""

from __future__ import annotations

import asyncio
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from daemon_support import SMALL, DaemonProcess
from message_support import (
    CAMERAS,
    MARKERSET,
    FakeDaemon,
    calibration_progress,
    frame_set,
    kinematics,
    labelled_markers,
    stats,
    status,
    validate,
)
from zmq_support import LOOPBACK_ANY

from mocapd.daemon import client
from mocapd.daemon.client import (
    Control,
    JobFailed,
    NoAnswer,
    Pose,
    ProtocolError,
    Refused,
    Subscriber,
)
from mocapd.daemon.core.config import ControlConfig
from mocapd.daemon.service.control import ControlServer, attach
from mocapd.daemon.wire import messages, token_file
from mocapd.daemon.wire.commands import COMMANDS

README = Path(__file__).resolve().parents[2] / "README.md"


# --- a publisher of our own ------------------------------------------------------------------------------------


class Publishing:
    """A PUB socket on loopback and a thread that publishes ``frames()`` (lists of frames) every 2 ms until the
    test ends."""

    def __init__(self, frames):
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(LOOPBACK_ANY)
        self.endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, args=(frames,), daemon=True)
        self.thread.start()

    def _loop(self, frames) -> None:
        for message in frames():
            if self.stop.wait(0.002):
                return
            self.pub.send_multipart(message)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        self.pub.close()
        self.ctx.term()


@pytest.fixture
def poses_with_a_gap():
    """Poses of frames 0, 1, 2, ... (frame 5 of every 10 never sent), and a status every 10 frames."""
    k, _ = kinematics()

    def frames():
        frame = 0
        while True:
            if frame % 10 != 5:
                fs = frame_set(frame)
                yield messages.pose(fs, k, stats(), t_publish_ns=time.monotonic_ns())
            if frame % 10 == 0:
                yield messages.status(status(), t_publish_ns=time.monotonic_ns())
            frame += 1

    p = Publishing(frames)
    yield p.endpoint
    p.close()


def test_poses_are_typed_and_the_frames_missed_are_counted(poses_with_a_gap):
    k, Rs = kinematics()
    with Subscriber(poses_with_a_gap, ["pose"], timeout_s=5) as sub:
        got = [next(iter(sub)) for _ in range(25)]
        gaps = sub.gaps["pose"]
    assert all(isinstance(p, Pose) for p in got)  # the status is not subscribed to
    frames = [p.frame for p in got]
    assert all(b - a in (1, 2) for a, b in zip(frames, frames[1:])) and not any(f % 10 == 5 for f in frames)
    assert gaps.received == 25 and gaps.missed == gaps.gaps == sum(b - a - 1 for a, b in zip(frames, frames[1:])) > 0
    pose = got[-1]
    assert (pose.run, pose.trigger_index) == (1, 100 + pose.frame) and pose.mode == "live" and not pose.recording
    assert pose.t_complete_ns - pose.t_trigger_ns == 3_000_000 and pose.t_receive_ns >= pose.t_publish_ns
    assert list(pose.segments) == list(MARKERSET.segments)
    thigh = pose.segments["r_thigh"]
    assert thigh.tracked and thigh.markers_used == 4 and thigh.residual_mm == pytest.approx(0.4)
    np.testing.assert_allclose(np.array(thigh.R), Rs["r_thigh"], atol=1e-9)
    np.testing.assert_allclose(thigh.origin_mm, k.segments["r_thigh"].pose.O[0], atol=1e-9)
    assert pose.segments["l_foot"] == client.Segment("l_foot", False, None, None, None, 1)
    knee = pose.angles("knee", "right")
    assert (knee.flexion, knee.adduction, knee.rotation) == (10.0, -2.5, 3.0)
    assert pose.angles("l_ankle").rotation is None  # the untracked foot's
    assert pose.angles("knee", "left") == pose.joint_angles_deg["l_knee"]
    with pytest.raises(KeyError, match="no joint 'r_elbow' in this pose"):
        pose.angles("elbow", "right")
    assert pose.raw["cameras"]["cam1"] == {"present": True, "dropped": 1, "out_of_sync": 2}


def test_several_topics_and_a_timeout(poses_with_a_gap):
    with Subscriber(poses_with_a_gap, ["pose", "status"], timeout_s=5) as sub:
        latest = {}
        for message in sub:
            latest[type(message)] = message
            if len(latest) == 2:
                break
    assert set(latest) == {Pose, client.Status}
    message = latest[client.Status]
    assert (message.rate_hz, message.frames, message.latency_p99_ms) == (199.5, 1234, 2.5)
    assert message.calibration is None and message.raw["cameras"]["cam2"]["connected"] is False
    # Nowhere publishing: receive gives None, iteration NoAnswer, once the timeout has passed.
    with zmq.Context() as ctx, ctx.socket(zmq.PUB) as silent:
        silent.bind(LOOPBACK_ANY)
        with Subscriber(silent.getsockopt_string(zmq.LAST_ENDPOINT), ["pose"], timeout_s=0.2) as sub:
            assert sub.receive(0.05) is None
            started = time.monotonic()
            with pytest.raises(NoAnswer, match="nothing published on tcp://127.0.0.1:.* within 0.2 s"):
                next(iter(sub))
            assert 0.2 <= time.monotonic() - started < 2
    with pytest.raises(client.MocapError, match="unknown topic 'poses'"):
        Subscriber(poses_with_a_gap, ["poses"])


def _other_markerset() -> tuple[dict, dict, dict]:
    """A description, a pose and a markers message of a marker set that is not the simulator's: an upper body,
    its joints named without a side, as docs/schema/ allows."""
    v = messages.SCHEMA_VERSION
    description = {
        "schema_version": v,
        "markerset": "upper-body",
        "segments": [
            {"name": "thorax", "parent": None, "side": None},
            {"name": "head", "parent": "thorax", "side": None},
            {"name": "r_upperarm", "parent": "thorax", "side": "right"},
        ],
        "joints": [
            {"name": "neck", "proximal": "thorax", "distal": "head"},
            {"name": "r_shoulder", "proximal": "thorax", "distal": "r_upperarm"},
        ],
        "markers": ["C7", "T10", "HEAD", "RSHO"],
        "cameras": ["north", "south"],
        "angle_order": ["flexion", "adduction", "rotation"],
    }
    R = [[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    pose = {
        "schema_version": v,
        "frame": 41,
        "run": None,
        "trigger_index": None,
        "t_board_us": None,
        "t_trigger_ns": 5_000,
        "t_complete_ns": 9_000,
        "t_publish_ns": 9_500,
        "skew_ns": 120,
        "mode": "replay",
        "recording": True,
        "cameras": {c: {"present": True, "dropped": 0, "out_of_sync": 0} for c in ("north", "south")},
        "segments": [
            {
                "name": "thorax",
                "tracked": True,
                "origin_mm": [10.0, 20.0, 1300.0],
                "R": R,
                "quaternion_wxyz": [0.7071067811865476, 0.0, 0.0, -0.7071067811865476],
                "residual_mm": 0.3,
                "markers_used": 3,
            },
            {
                "name": "head",
                "tracked": False,
                "origin_mm": None,
                "R": None,
                "quaternion_wxyz": None,
                "residual_mm": None,
                "markers_used": 0,
            },
        ],
        "joint_angles_deg": {"neck": [None, None, None], "r_shoulder": [45.5, 12.0, -3.25]},
    }
    markers = {
        "schema_version": v,
        "frame": 41,
        "trigger_index": None,
        "t_trigger_ns": 5_000,
        "t_publish_ns": 9_600,
        "labelled": [
            {
                "name": "C7",
                "xyz_mm": [1.0, 2.0, 3.0],
                "residual_mm": 0.2,
                "cameras": ["north", "south"],
                "flags": [],
                "source": "subject",
            },
            {"name": "HEAD", "xyz_mm": None, "residual_mm": None, "cameras": [], "flags": ["occluded"], "source": None},
        ],
        "unlabelled": [{"xyz_mm": [7.0, 8.0, 9.0], "residual_mm": 0.5, "cameras": ["north", "south"]}],
        "confidence": {"thorax": 0.9, "head": 0.0},
        "identification_age": 6,
    }
    for name, m in (("description", description), ("pose", pose), ("markers", markers)):
        validate(name, m)
    return description, pose, markers


def test_messages_of_another_marker_set_over_a_real_socket():
    description, pose, markers = _other_markerset()
    frames = [[topic, json.dumps(m).encode()] for topic, m in zip(messages.TOPICS[:2], (pose, markers))]
    frames.append([messages.DESCRIPTION, json.dumps(description).encode()])
    p = Publishing(lambda: iter(frames * 10_000))
    try:
        got = {}
        with Subscriber(p.endpoint, ["pose", "markers", "description"], timeout_s=5) as sub:
            for message in sub:
                got[type(message)] = message
                if len(got) == 3:
                    break
    finally:
        p.close()
    d = got[client.Description]
    assert d.markerset == "upper-body" and d.cameras == ("north", "south") and d.markers[-1] == "RSHO"
    assert d.segments[2] == client.SegmentInfo("r_upperarm", "thorax", "right")
    assert d.joints[0] == client.Joint("neck", "thorax", "head")
    typed = got[Pose]
    assert (typed.frame, typed.run, typed.trigger_index) == (41, None, None)
    assert (typed.mode, typed.recording) == ("replay", True)
    assert list(typed.segments) == ["thorax", "head"] and typed.segments["thorax"].R[1] == (-1.0, 0.0, 0.0)
    assert typed.segments["thorax"].origin_mm == (10.0, 20.0, 1300.0) and typed.segments["head"].origin_mm is None
    assert typed.angles("shoulder", "right").flexion == 45.5 and typed.angles("neck") == client.Angles(None, None, None)
    m = got[client.Markers]
    assert m.labelled["C7"].xyz_mm == (1.0, 2.0, 3.0) and m.labelled["C7"].source == "subject"
    assert (
        m.labelled["HEAD"].flags == ("occluded",) and m.unlabelled == ((7.0, 8.0, 9.0),) and m.confidence["head"] == 0
    )
    assert m.identification_age == 6


def test_a_subscriber_attached_to_an_event_loop_hands_on_every_message_and_each_garbled_one_as_an_error():
    description, pose, _ = _other_markerset()
    good = [messages.POSE, json.dumps(pose).encode()]
    frames = [good, [messages.POSE, b"{not json"], [messages.DESCRIPTION, json.dumps(description).encode()]]
    p = Publishing(lambda: iter(frames * 10_000))

    async def attached() -> tuple[list, list]:
        got, errors = [], []
        loop = asyncio.get_running_loop()
        with Subscriber(p.endpoint, ["pose", "description"]) as sub:
            sub.attach(loop, got.append, errors.append)
            deadline = loop.time() + 10
            while len(got) < 20 and loop.time() < deadline:
                await asyncio.sleep(0.01)
            sub.detach(loop)
        return got, errors

    try:
        got, errors = asyncio.run(attached())
    finally:
        p.close()
    kinds = {type(m) for m in got}
    assert len(got) >= 20 and kinds == {Pose, client.Description}, kinds
    assert errors and all(isinstance(e, ProtocolError) and "pose message" in str(e) for e in errors), errors[:1]


def test_each_topic_from_the_daemons_own_builders():
    m = client.parse(messages.markers(frame_set(3), labelled_markers(), t_publish_ns=7), 11)
    assert isinstance(m, client.Markers) and (m.frame, m.t_publish_ns, m.t_receive_ns) == (3, 7, 11)
    first, second = list(m.labelled.values())[:2]
    assert first.source == "subject" and second.flags == ("predicted", "reidentified") and second.xyz_mm == (4, 5, 6)
    assert m.unlabelled == ((7.0, 8.0, 9.0),) and m.confidence == {"pelvis": 0.977, "r_thigh": 0.0}
    assert m.identification_age == 4
    c = client.parse(messages.calibration(calibration_progress("failed"), t_publish_ns=1))
    assert isinstance(c, client.Calibration) and c.over and c.phase == "failed" and "too few wand samples" in c.error
    assert not client.parse(messages.calibration(calibration_progress(), t_publish_ns=1)).over
    s = client.parse(messages.status(status(calibration=calibration_progress("done")), t_publish_ns=1))
    assert s.calibration.phase == "done" and s.calibration.result["loaded"] is True
    d = client.parse(messages.description(messages.Description(MARKERSET, CAMERAS)))
    assert d.cameras == CAMERAS and [j.name for j in d.joints] == list(MARKERSET.joints)


def test_malformed_messages_raise_protocol_errors_naming_them():
    _, pose, _ = _other_markerset()
    broken = {**pose, "segments": [{"name": "thorax", "tracked": True}]}
    with pytest.raises(ProtocolError, match="pose message: malformed"):
        client.parse([messages.POSE, json.dumps(broken).encode()])
    with pytest.raises(ProtocolError, match="pose message: malformed"):
        client.parse([messages.POSE, json.dumps({**pose, "joint_angles_deg": {"neck": [1.0]}}).encode()])
    with pytest.raises(ProtocolError, match="schema_version '2.0' is not compatible"):
        client.parse([messages.POSE, json.dumps({**pose, "schema_version": "2.0"}).encode()])
    with pytest.raises(ProtocolError, match="lacks segments"):
        client.parse([messages.POSE, json.dumps({k: v for k, v in pose.items() if k != "segments"}).encode()])


# --- a control server with a fake daemon ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def control(tmp_path_factory):
    """A control server answering for :class:`~message_support.FakeDaemon`; its token in a file of its own."""
    folder = tmp_path_factory.mktemp("control")
    server = ControlServer(ControlConfig(endpoint=LOOPBACK_ANY, token_file=str(folder / "fake.token")))
    token_file.create(server.token_file, server.token)
    daemon = FakeDaemon(folder)
    attach(server, daemon)
    stop = threading.Event()
    thread = threading.Thread(target=server.serve, args=(stop,), kwargs={"poll_timeout_s": 0.05}, daemon=True)
    thread.start()
    yield server, daemon
    stop.set()
    thread.join(timeout=2)
    server.close()


def test_one_method_per_command_of_the_table():
    assert {name for name in dir(Control) if not name.startswith("_")} >= {n.replace("-", "_") for n in COMMANDS}


def test_control_commands_answer_typed_or_raise_the_refusal(control, tmp_path):
    server, daemon = control
    with Control(server.endpoint, token_files=(server.token_file,), timeout_s=5) as c:
        s = c.status()
        assert isinstance(s, client.Status) and s.frames == 1234 and s.t_receive_ns is None
        assert c.description().markerset == MARKERSET.name
        assert c.record_start("walk-7") == {"directory": "/sessions/walk-7"} and daemon.recording == "walk-7"
        c.record_stop()
        with pytest.raises(Refused) as refused:
            c.record_stop()
        assert (refused.value.command, refused.value.code) == ("record-stop", "failed")
        assert str(refused.value) == "failed: record-stop: not recording" and refused.value.token_file is None
        with pytest.raises(Refused, match="bad-args: calibrate-subject: frames: expected an integer from 1 to 2000"):
            c.calibrate_subject(frames=0)
        subject = tmp_path / "s.toml"
        subject.write_text("")
        job = c.wait_job(c.load_subject(str(subject))["job"])
        assert job["state"] == "done" and job["result"] == {"loaded": str(subject)}
        bad = tmp_path / "bad"
        bad.write_text("")
        with pytest.raises(JobFailed, match=rf"job \d+ failed: failed: {bad}: no such subject") as failed:
            c.wait_job(c.load_subject(str(bad))["job"])
        assert failed.value.job["state"] == "failed"
        running = c.calibrate_subject(frames=1500)["job"]
        with pytest.raises(NoAnswer, match="still running after 0.3 s"):
            c.wait_job(running, poll_s=0.05, timeout_s=0.3)
        assert c.job(running["id"])["job"]["state"] == "running"
        assert c.cancel(running["id"])["job"]["state"] == "cancelled"
    wrong = tmp_path / "wrong.token"
    wrong.write_text("not-the-token\n")
    with Control(server.endpoint, token_files=(wrong,)) as c:
        with pytest.raises(Refused) as refused:
            c.shutdown()
        assert refused.value.code == "unauthorized" and refused.value.token_file == wrong
        assert f"(sent the token of {wrong})" in str(refused.value) and not daemon.stopping.is_set()
        assert c.status().mode == "live"  # a read command needs no token
    with Control(server.endpoint, token_files=(tmp_path / "a", tmp_path / "b")) as c:
        with pytest.raises(client.MocapError, match=r"record-start needs the daemon's control token: .*looked for"):
            c.record_start()


def test_no_daemon_is_no_answer():
    with zmq.Context() as ctx, ctx.socket(zmq.REP) as s:
        s.bind(LOOPBACK_ANY)
        endpoint = s.getsockopt_string(zmq.LAST_ENDPOINT)
        s.unbind(endpoint)
    with Control(endpoint, timeout_s=0.2) as c:
        with pytest.raises(NoAnswer, match="no reply from .* within 0.2 s"):
            c.status()
        with pytest.raises(client.MocapError, match="unknown command 'record'"):
            c.call("record")
    with pytest.raises(client.MocapError, match="cannot connect to 'nowhere'"):
        Subscriber("nowhere")
    with Control("nowhere") as c, pytest.raises(client.MocapError, match="cannot connect to 'nowhere'"):
        c.status()


def test_the_library_starts_without_the_daemons_numerical_libraries():
    code = "import sys, mocapd.daemon.client; print(sorted({'scipy', 'cv2'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


# --- a real daemon -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim_daemon(tmp_path_factory):
    with DaemonProcess(tmp_path_factory.mktemp("sim"), scenario=SMALL) as daemon:
        yield daemon
        daemon.stop()


@pytest.mark.slow
def test_against_mocapd_run_sim(sim_daemon):
    """Contiguous typed poses with the right knee's flexion, a status, and a refused command."""
    with Subscriber(sim_daemon.endpoints["publish"], ["pose", "description"], timeout_s=30) as sub:
        description = next(m for m in sub if isinstance(m, client.Description))
        poses = []
        for message in sub:
            if isinstance(message, Pose):
                poses.append(message)
            if len(poses) == 20:
                break
        gaps = sub.gaps["pose"]
    assert description.markerset == "lower-extremity" and "r_knee" in [j.name for j in description.joints]
    frames = [p.frame for p in poses]
    assert frames == list(range(frames[0], frames[0] + 20)) and gaps.missed == 0
    flexion = [p.angles("knee", "right").flexion for p in poses]
    assert flexion == [p.raw["joint_angles_deg"]["r_knee"][0] for p in poses]
    assert all(f is not None and -20 < f < 100 for f in flexion), flexion
    assert all(p.segments["r_shank"].tracked for p in poses)
    with Control(sim_daemon.endpoints["control"], token_files=(sim_daemon.token_path,), timeout_s=30) as c:
        s = c.status()
        assert s.mode == "live" and s.frames > frames[-1] - 5 and s.rate_hz > 0
        with pytest.raises(Refused, match="failed: .*is not a session name") as refused:
            c.record_start("..")
        assert refused.value.code == "failed"
        with pytest.raises(Refused) as refused:
            c.record_stop()
        assert refused.value.code == "failed"


def readme_example() -> str:
    """The Python block of the README's "Writing a client"."""
    section = README.read_text().split("## Writing a client", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    return code


@pytest.mark.slow
def test_the_readme_example_runs(sim_daemon):
    code = readme_example()
    assert len(code.strip().splitlines()) <= 10 and client.DEFAULT_PUBLISH in code
    code = code.replace(client.DEFAULT_PUBLISH, sim_daemon.endpoints["publish"])
    example = subprocess.Popen(
        [sys.executable, "-u", "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        lines = [example.stdout.readline() for _ in range(10)]
    finally:
        example.kill()
        _, err = example.communicate(timeout=30)
    shown = [re.fullmatch(r"frame (\d+): right knee flexion (\S+) deg, shank at \((.*)\) mm\n", line) for line in lines]
    assert all(shown), (lines, err)
    frames = [int(m.group(1)) for m in shown]
    assert frames == list(range(frames[0], frames[0] + 10))
    assert all(-20 < float(m.group(2)) < 100 for m in shown)
