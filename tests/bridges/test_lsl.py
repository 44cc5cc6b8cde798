"""The LSL outlets (``mocapd lsl``) against a real ``pylsl`` inlet on this machine (discovery kept on loopback, in a
session of this test's own), beside a real ``mocapd run --sim``: the streams resolve by type, their metadata
parses, their rate is the daemon's, and every sample is the daemon's ZeroMQ message of the same frame, stamped
with its trigger time on LSL's clock."""

from __future__ import annotations

import os
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from bridge_support import BridgeProcess, Recorder
from daemon_support import RATE_HZ, SMALL, SYNC, DaemonProcess

F32 = np.finfo(np.float32).eps / 2
"""A float64 rounded to float32 moves by at most this times its magnitude (round to nearest)."""
CLOCK_TOLERANCE_S = 1e-4
"""The trigger time → LSL time offset holds to 0.1 ms (it is one constant: docs/lsl.md)."""
PULL_S = 5.0


@pytest.fixture(scope="module")
def lsl_config(tmp_path_factory):
    """A liblsl configuration for this test's process and the bridge: discovery on this host, in a session of its
    own (others on the machine do not see these streams, nor these inlets theirs)."""
    path = tmp_path_factory.mktemp("lsl") / "lsl_api.cfg"
    path.write_text(f"[multicast]\nResolveScope = machine\n[lab]\nSessionID = mocapd-test-{os.getpid()}\n")
    os.environ["LSLAPICFG"] = str(path)  # read by liblsl on first use, in this process too
    return path


@pytest.fixture(scope="module")
def rig(tmp_path_factory, lsl_config):
    tmp = tmp_path_factory.mktemp("lsl_rig")
    with DaemonProcess(tmp, scenario=SMALL, extra=SYNC + f'[record]\ndirectory = "{tmp / "sessions"}"\n') as daemon:
        control = ("--control", daemon.endpoints["control"])
        env = {"LSLAPICFG": str(lsl_config)}
        with BridgeProcess("lsl", daemon, *control, ready=r"outlets \S+-markers", env=env) as b:
            yield daemon, b


def _f32(received, sent) -> np.ndarray:
    sent, received = np.asarray(sent, float), np.asarray(received, float)
    return np.where(np.isnan(sent), np.isnan(received), np.abs(received - sent) <= F32 * np.abs(sent) + 1e-300)


def _pull(seconds: float):
    import pylsl

    infos = pylsl.resolve_byprop("type", "MoCap", minimum=2, timeout=10.0)
    by_name = {i.name(): i for i in infos}
    assert {"mocapd-markers", "mocapd-segments"} <= set(by_name), sorted(by_name)
    inlets = {n: pylsl.StreamInlet(by_name[f"mocapd-{n}"]) for n in ("markers", "segments")}
    meta = {n: ET.fromstring(inlet.info(timeout=5.0).as_xml()) for n, inlet in inlets.items()}
    for inlet in inlets.values():
        inlet.open_stream(timeout=5.0)
    got = {n: [] for n in inlets}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for n, inlet in inlets.items():
            samples, stamps = inlet.pull_chunk(timeout=0.05)
            got[n] += zip(stamps, samples)
    for inlet in inlets.values():
        inlet.close_stream()
    return meta, got


def _check(daemon, seconds: float):
    recorder = Recorder(daemon.endpoints["publish"]).start()
    try:
        time.sleep(0.5)
        meta, got = _pull(seconds)
        time.sleep(0.3)
    finally:
        recorder.stop()
    poses = sorted(recorder.poses.values(), key=lambda p: p.t_trigger_ns)
    triggers = np.array([p.t_trigger_ns for p in poses])
    offsets = {}
    for n, samples in got.items():
        assert len(samples) >= 0.8 * seconds * RATE_HZ, f"{n}: {len(samples)} samples in {seconds} s"
        stamps = np.array([t for t, _ in samples])
        nearest = np.abs(stamps[:, None] * 1e9 - triggers[None, :]).argmin(axis=1)
        frames = [poses[i].frame for i in nearest]
        assert frames == list(range(frames[0], frames[0] + len(frames))), f"{n}: samples missing"
        offsets[n] = stamps - triggers[nearest] / 1e9
        for (_, sample), i in zip(samples, nearest):
            pose, d = poses[i], recorder.description
            # by the description's names: before the subject is identified a frame has none (all NaN here)
            if n == "markers":
                labelled = recorder.markers[pose.frame].labelled
                sent = [getattr(labelled.get(m), "xyz_mm", None) or [np.nan] * 3 for m in d.markers]
            else:
                segments = {s["name"]: s for s in pose.raw["segments"]}
                sent = [v for g in d.segments for v in (segments.get(g.name, {}).get("origin_mm") or [None] * 3)
                        + (segments.get(g.name, {}).get("quaternion_wxyz") or [None] * 4)]  # fmt: skip
                sent += [v for j in d.joints for v in pose.raw["joint_angles_deg"].get(j.name, [None] * 3)]
            assert _f32(sample, np.array(sent, dtype=float).ravel()).all(), (n, pose.frame)
    all_offsets = np.concatenate(list(offsets.values()))
    assert np.ptp(all_offsets) <= CLOCK_TOLERANCE_S, f"offset spread {np.ptp(all_offsets) * 1e3:.3f} ms"
    return meta, recorder.description


def test_an_inlet_resolves_both_streams_by_type_and_pulls_the_daemons_frames_on_its_trigger_clock(rig):
    daemon, _ = rig
    meta, d = _check(daemon, PULL_S)
    markers, segments = meta["markers"], meta["segments"]
    for info in (markers, segments):
        assert info.findtext("type") == "MoCap"
        assert float(info.findtext("nominal_srate")) == RATE_HZ
        assert info.findtext("channel_format") == "float32"
        assert info.findtext("desc/acquisition/manufacturer") == "mocapd"
    assert [m.findtext("label") for m in markers.findall("desc/setup/markers/marker")] == list(d.markers)
    channels = markers.findall("desc/channels/channel")
    assert int(markers.findtext("channel_count")) == len(channels) == 3 * len(d.markers)
    assert [(c.findtext("marker"), c.findtext("type"), c.findtext("unit")) for c in channels[:3]] == [
        (d.markers[0], "PositionX", "mm"), (d.markers[0], "PositionY", "mm"), (d.markers[0], "PositionZ", "mm")
    ]  # fmt: skip
    objects = [o.findtext("label") for o in segments.findall("desc/setup/objects/object")]
    assert objects == [s.name for s in d.segments] + [j.name for j in d.joints]
    channels = segments.findall("desc/channels/channel")
    assert len(channels) == 7 * len(d.segments) + 3 * len(d.joints)
    assert [c.findtext("type") for c in channels[:7]] == [
        "PositionX", "PositionY", "PositionZ", "OrientationA", "OrientationB", "OrientationC", "OrientationD"
    ]  # fmt: skip


@pytest.mark.slow
def test_the_lsl_time_minus_the_trigger_time_is_constant_over_a_minute(rig):
    daemon, _ = rig
    _check(daemon, 60.0)


EVENT_CLOCK_S = 1e-3
"""An event's time reaches the daemon through liblsl's clock correction of the marker stream, which on one host is
the estimate of a zero offset from probes that go over loopback: its error is under half a probe's round trip,
well under 1 ms on a loaded machine (the daemon's ``t_ns`` is the marker's LSL time minus the bridge's offset)."""


def test_another_programs_markers_are_the_daemons_events_published_recorded_and_exported(rig, tmp_path):
    import ezc3d
    import pylsl

    from mocapd.daemon.bridges.lsl import clock
    from mocapd.daemon.cli.export import export
    from mocapd.daemon.client import Control, Event, Subscriber
    from mocapd.daemon.io.record.session import SessionReader

    daemon, bridge = rig
    info = pylsl.StreamInfo("stimulus-7", "Markers", 1, pylsl.IRREGULAR_RATE, pylsl.cf_string, "stim-7")
    outlet = pylsl.StreamOutlet(info)
    bridge.wait_for(r"reading the Markers stream 'stimulus-7'", timeout_s=15.0)
    assert outlet.wait_for_consumers(timeout=10.0)
    offset_s = clock.offset_s()
    labels = ["go, left foot", "Stop ✋", "trial 3: start"]
    with (
        Control(daemon.endpoints["control"], token_files=(daemon.token_path,)) as control,
        Subscriber(daemon.endpoints["publish"], topics=["event"], timeout_s=10.0) as events,
    ):
        time.sleep(0.3)  # subscribed before the first event
        session = control.record_start("with-events")["directory"]
        pushed = []
        for label in labels:
            pushed.append(pylsl.local_clock())
            outlet.push_sample([label], pushed[-1])
            time.sleep(0.2)
        got = [events.receive() for _ in labels]
        time.sleep(0.2)
        control.record_stop()
    assert all(isinstance(e, Event) for e in got)
    assert [(e.label, e.source) for e in got] == [(label, "stimulus-7") for label in labels]
    expected_ns = np.array([(t - offset_s) * 1e9 for t in pushed])
    assert np.abs(np.array([e.t_ns for e in got]) - expected_ns).max() <= EVENT_CLOCK_S * 1e9
    recorded = SessionReader(session).events()
    assert [(e.label, e.t_ns, e.source) for e in recorded] == [(e.label, e.t_ns, e.source) for e in got]
    export(session, c3d=tmp_path / "events.c3d")
    c3d = ezc3d.c3d(str(tmp_path / "events.c3d"))
    first = next(fs for fs, _ in SessionReader(session).frame_sets())  # the first frame set recorded: C3D frame 1 + it
    rate = float(c3d["parameters"]["POINT"]["RATE"]["value"][0])
    times = np.array(c3d["parameters"]["EVENT"]["TIMES"]["value"][1], float)
    want = np.array([first.frame / rate + (e.t_ns - first.t_trigger_ns) / 1e9 for e in got])
    assert c3d["parameters"]["EVENT"]["LABELS"]["value"] == labels
    assert np.allclose(times, want, rtol=np.finfo(np.float32).eps, atol=1e-6)  # stored as float32
