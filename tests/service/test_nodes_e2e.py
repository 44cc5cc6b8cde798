"""End to end on loopback: ``mocapd run --sim`` whose 8 cameras are served by three ``mocapd node`` processes (3/3/2,
wired to its simulated board by the simulated cable), one of them with a clock 37 ms ahead and 100 ppm fast; the
session it records replays, on one host, to the poses it published; no frame set mixes pulses; a node killed and
started again is re-admitted at once, and the sets without its cameras are counted."""

from __future__ import annotations

import time

import pytest
import zmq
from daemon_support import RATE_HZ, DaemonProcess, collect
from message_support import validate
from node_support import NODE_SCENARIO, NodeProcess, central_extra, free_port, pulses_kept
from replay_support import content, replayed

from mocapd.daemon.cli import devices
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.wire import messages

pytestmark = pytest.mark.slow

SPLIT = {"a": ("cam0", "cam1", "cam2"), "b": ("cam3", "cam4", "cam5"), "c": ("cam6", "cam7")}
SKEWED = "b"
OFFSET_MS, DRIFT_PPM = 37.0, 100.0
CLOCK_TOLERANCE_US = 200.0
"""The issue's bound on the offset estimate; on loopback a round trip takes 0.1–1 ms on this loaded machine, so the
estimate's own bound (half the worst round trip it uses) is about as large."""
READMITTED_S = 1.0
"""A node is admitted by its first status, sent as its link starts; the status interval is 0.2 s."""


def _node(daemon, ctx, name: str) -> dict:
    return daemon.request(ctx, "status").result["nodes"][name]


def _until(condition, *, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while not (value := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(0.05)
    return value


def test_three_nodes_serve_the_rig_and_its_session_replays_to_the_same_poses(tmp_path):
    endpoint, cable = f"tcp://127.0.0.1:{free_port()}", f"ipc://{tmp_path}/cable"
    scenario = tmp_path / "node-scenario.toml"
    scenario.write_text(NODE_SCENARIO)
    cameras = {name: [(cid, cid) for cid in ids] for name, ids in SPLIT.items()}
    daemon = DaemonProcess(
        tmp_path,
        scenario=NODE_SCENARIO,
        extra=central_extra(cameras, endpoint=endpoint, cable=cable)
        + f'[record]\ndirectory = "{tmp_path / "sessions"}"\n',
    )
    daemon.args += ["--record", "nodes"]
    nodes = {
        name: NodeProcess(
            tmp_path,
            name,
            ids,
            endpoint=endpoint,
            cable=cable,
            scenario=scenario,
            rate_hz=RATE_HZ,
            args=["--clock-offset-ms", str(OFFSET_MS), "--clock-drift-ppm", str(DRIFT_PPM)] if name == SKEWED else (),
        )
        for name, ids in cameras.items()
    }
    ctx = zmq.Context()
    try:
        for node in nodes.values():
            node.start()
        daemon.start()
        got = collect(ctx, daemon.endpoints["publish"], until=lambda g: len(g[b"pose"]) >= 5 * RATE_HZ, timeout_s=90)
        assert all(_node(daemon, ctx, name)["connected"] for name in nodes), daemon.log()

        # the skewed node's clock, as estimated, against the one it logged
        offset_ns, drift_ppm, origin_ns = nodes[SKEWED].clock()
        before = time.monotonic_ns()
        status = daemon.request(ctx, "status").result
        at = (before + time.monotonic_ns()) / 2
        validate("status", {"schema_version": messages.SCHEMA_VERSION, **status})
        truth_us = (offset_ns + drift_ppm * 1e-6 * (at - origin_ns)) / 1e3
        skewed = status["nodes"][SKEWED]
        error_us = abs(skewed["clock_offset_us"] - truth_us)
        assert error_us <= skewed["clock_uncertainty_us"] + 1, (skewed, truth_us)
        assert error_us < CLOCK_TOLERANCE_US, (skewed, truth_us)
        assert abs(skewed["clock_drift_ppm"] - DRIFT_PPM) < 50, skewed  # (over a window of a few s)
        for name in set(nodes) - {SKEWED}:
            other = status["nodes"][name]
            assert abs(other["clock_offset_us"]) <= min(other["clock_uncertainty_us"] + 1, CLOCK_TOLERANCE_US), other
        print(
            f"\nclock of node {SKEWED}: estimated {skewed['clock_offset_us']:.0f} µs "
            f"± {skewed['clock_uncertainty_us']:.0f}, true {truth_us:.0f} µs; link latency p50/p99 "
            f"{skewed['latency_p50_us']:.0f}/{skewed['latency_p99_us']:.0f} µs"
        )

        # mocapd devices lists the nodes' cameras, as the daemon reports them
        listed = devices.daemon_node_section(daemon.endpoints["control"], timeout_s=5)
        assert [f.url for f in listed.found] == [f"node://{name}/{cid}" for name, ids in SPLIT.items() for cid in ids]
        assert all("connected, delivering" in f.description for f in listed.found), listed

        # node c killed, then started again
        dropped_before = {cid: c["dropped"] for cid, c in daemon.request(ctx, "status").result["cameras"].items()}
        nodes["c"].kill()
        _until(lambda: not _node(daemon, ctx, "c")["connected"], timeout_s=5, what="node c gone")
        time.sleep(1.0)
        status = daemon.request(ctx, "status").result
        assert not status["cameras"]["cam6"]["connected"] and not status["cameras"]["cam7"]["connected"]
        gone = [f.description for f in devices.node_section(status).found if f.url.startswith("node://c/")]
        assert len(gone) == 2 and all("node c not connected, not delivering" in d for d in gone), gone
        nodes["c"].start()
        linked = nodes["c"].wait_for("sending to", timeout_s=60)
        _until(lambda: _node(daemon, ctx, "c")["connected"], timeout_s=10, what="node c back")
        assert time.monotonic() - linked < READMITTED_S + 0.2, "node c was not re-admitted within 1 s"
        _until(lambda: daemon.request(ctx, "status").result["cameras"]["cam6"]["connected"], timeout_s=5, what="cam6")
        time.sleep(1.0)
        status = daemon.request(ctx, "status").result
        assert status["nodes"]["c"]["admissions"] == 2
        missed = {cid: c["dropped"] - dropped_before[cid] for cid, c in status["cameras"].items()}
        assert missed["cam6"] >= RATE_HZ and missed["cam7"] >= RATE_HZ, missed  # (a second and more without them)
        assert daemon.request(ctx, "shutdown").ok
        assert daemon.process.wait(30) == 0, daemon.log()
    finally:
        ctx.destroy(linger=0)
        for node in nodes.values():
            node.__exit__()
        daemon.__exit__()
    assert len(got[b"pose"]) >= 5 * RATE_HZ

    # no frame set mixes pulses (each camera's frames keep their distance to the pulses' index in a run of its node)
    reader = SessionReader(tmp_path / "sessions" / "nodes")
    assert set(pulses_kept(reader)) == {f"cam{i}" for i in range(8)}
    without_c = 0
    for fs, _ in reader.frame_sets():
        present = {c.camera_id for c in fs.centroids if c is not None}
        without_c += "cam6" not in present and "cam7" not in present and len(present) == 6
    assert without_c >= RATE_HZ  # the sets while node c was away: the other six cameras, counted incomplete

    # the session replays, on one host, to what was published from the nodes' centroids
    live = [m for _, r in reader.frame_sets() for m in r.published]
    assert sum(m[0] == messages.POSE for m in live) >= 5 * RATE_HZ
    again, _ = replayed(reader.directory, tmp_path / "mocapd.toml")
    assert [content(m) for m in again] == [content(m) for m in live]
