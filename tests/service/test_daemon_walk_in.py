"""End to end, a lab's subject with no standing start: ``mocapd run --sim`` given a subject file (``model.subject``)
of a CAST-style marker set (names with dots, rhombic thigh plates), while the simulated subject walks into the
volume from 1.5 m outside it. The daemon does not wait for a static pose: the subject is identified from its own
geometry as it comes into view (in the identification worker, :mod:`mocapd.daemon.stages.identify.background`), and the
poses published from then on match the truth, with no frame set dropped while it was acquired. Without a subject
file, with ``model.template``: identified from the marker set's template, then calibrated from its walking."""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from daemon_support import RATE_HZ, SMALL, SYNC, DaemonProcess, collect, pose_errors
from reconstruct_support import TEST_DATA

from mocapd.daemon.stages.model.subject import calibrate, save_subject

pytestmark = pytest.mark.slow

CAST = TEST_DATA / "markersets" / "cast-clusters.toml"
MEDIAL = '["Femur.Ep.Med.R", "Femur.Ep.Med.L", "Tibia.Mall.R", "Tibia.Mall.L"]'
TRACKED_POSES = 40
"""Poses in a row with every segment tracked, after which the run is stopped."""


def _tracked_in_a_row(got) -> bool:
    poses = got[b"pose"][-TRACKED_POSES:]
    return len(poses) == TRACKED_POSES and all(s["tracked"] for p in poses for s in p["segments"])


def _identified(status: dict) -> bool:
    return bool((status["identification"] or {}).get("identified"))


def test_a_subject_walking_in_is_identified_from_its_file_without_a_static_pose(tmp_path):
    scenario = f'markerset = "{CAST}"\nremove_after_static = {MEDIAL}\nwalk_in_mm = 1500.0\n' + SMALL
    subject_path = tmp_path / "subject.toml"
    daemon = DaemonProcess(
        tmp_path, scenario=scenario, extra=SYNC + f'[model]\nmarkerset = "{CAST}"\nsubject = "{subject_path}"\n'
    )
    world = daemon.world()
    save_subject(calibrate(world.markerset, world.standing[None], static="the simulator's standing pose"), subject_path)
    walking_s = world.spec.static_s + world.spec.blend_s  # the poses pose_errors scores start here
    ctx = zmq.Context()
    try:
        with daemon:
            got = collect(
                ctx,
                daemon.endpoints["publish"],
                until=lambda got: (
                    _tracked_in_a_row(got)
                    and (got[b"pose"][-1]["t_board_us"] / 1e6 > walking_s + TRACKED_POSES / RATE_HZ)
                    and any(_identified(s) for s in got[b"status"])
                ),
                timeout_s=120,
            )
            status = daemon.request(ctx, "status").result
            assert daemon.stop() == 0, daemon.log()
    finally:
        ctx.destroy(linger=0)
    log = "".join(daemon.log_lines)
    assert "subject identified from its own geometry" in log, daemon.log()
    assert "static pose" not in log and "static calibration" not in log, daemon.log()
    poses = got[b"pose"]
    first = next(k for k, p in enumerate(poses) if any(s["tracked"] for s in p["segments"]))
    assert first > 0, "tracked from the first pose: the subject did not walk in"
    frames = [p["frame"] for p in poses]
    assert frames == list(range(frames[0], frames[0] + len(frames))), "a frame set was dropped"
    assert status["stages"]["processing"]["dropped"] == 0 and status["stages"]["processing"]["errors"] == 0
    # (the status published while the subject was tracked: the one asked for after the run says now, and the
    # checks of the stream above lag it by seconds on a loaded machine, by when the subject may have walked out)
    identification = next(s["identification"] for s in got[b"status"] if _identified(s))
    assert identification["source"] == "subject", identification
    assert identification["acquisitions"] >= 1 and status["stages"]["processing"]["labelled"] == 1
    sources = {m["source"] for message in got[b"markers"] for m in message["labelled"]}
    assert "subject" in sources and "static" not in sources, sources
    angle, origin = pose_errors(world, poses[first:], exposure_us=500.0)
    print(
        f"\nidentified at pose {first} of {len(poses)}; then {len(angle)} segment poses: orientation median "
        f"{np.median(angle):.2f} deg, origin median {np.median(origin):.2f} mm (max {angle.max():.2f} deg, "
        f"{origin.max():.2f} mm)"
    )
    assert np.median(angle) <= 0.5 and np.median(origin) <= 2.0  # a wrong label is tens of mm and degrees


def test_a_subject_walking_in_with_no_subject_file_is_identified_from_the_template_and_calibrated(tmp_path):
    """``model.template``: no subject file, no static capture; every marker worn (the segment model needs the
    medial ones). The status says the labels came from the template, then that the subject calibrated itself."""
    scenario = f'markerset = "{CAST}"\nremove_after_static = []\nwalk_in_mm = 1000.0\n' + SMALL
    daemon = DaemonProcess(
        tmp_path, scenario=scenario, extra=SYNC + f'[model]\nmarkerset = "{CAST}"\ntemplate = true\n'
    )

    def calibrated(got) -> bool:
        return bool(got[b"status"]) and (got[b"status"][-1]["identification"] or {}).get("source") == "self-calibrated"

    ctx = zmq.Context()
    try:
        with daemon:
            got = collect(ctx, daemon.endpoints["publish"], until=calibrated, timeout_s=120)
            assert daemon.stop() == 0, daemon.log()
    finally:
        ctx.destroy(linger=0)
    log = "".join(daemon.log_lines)
    assert "template identification" in log and "subject calibrated from frames" in log, daemon.log()
    assert "static pose" not in log, daemon.log()
    sources = [(s["identification"] or {}).get("source") for s in got[b"status"]]
    assert "template" in sources and sources.index("template") < sources.index("self-calibrated"), sources
    labels = {m["source"] for message in got[b"markers"] for m in message["labelled"]}
    assert "template" in labels, labels
