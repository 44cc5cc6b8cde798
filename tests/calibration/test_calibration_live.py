"""The live wand calibration's stages without a daemon (daemon/service/wand_capture.py): the command's arguments, the
capture fed frame set by frame set with sim/wand.py's centroids and its progress, the solve to files, and the
errors that name the problem."""

from __future__ import annotations

import numpy as np
import pytest
from wand_support import pose_errors, ring

from mocapd.daemon.calibration.wand import Wand, label
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile
from mocapd.daemon.service import wand_capture as live
from mocapd.daemon.stages.assemble import FrameSet
from mocapd.daemon.stages.detect import Centroids
from mocapd.daemon.wire.messages import RequestError
from mocapd.sim import wand as simwand

PERIOD_NS = 10_000_000
START_NS = 10**12


def frame_sets(camera_ids, centroids, *, first: int = 0) -> list[FrameSet]:
    """FrameSets of the observed ``centroids[f][c]`` (n, 2) px, 100 Hz from :data:`START_NS` + ``first`` periods."""
    out = []
    for f, frame in enumerate(centroids, first):
        t_ns = START_NS + f * PERIOD_NS
        members = tuple(
            Centroids(
                cid,
                f,
                f,
                t_ns,
                t_ns,
                uv,
                uv,
                np.full(len(uv), 9.0),
                np.full(len(uv), 3.4),
                np.ones(len(uv)),
                np.zeros(len(uv), np.uint8),
            )
            for cid, uv in zip(camera_ids, frame)
        )
        out.append(FrameSet(f, 1, f, f * 10_000, t_ns, t_ns + 2_000_000, tuple(camera_ids), members))
    return out


@pytest.fixture(scope="module")
def rig_capture():
    """The default ring, 20 frames of the L-frame then 300 of the wand (sim/wand.py, 0.1 px noise)."""
    cameras = ring()
    lframe = simwand.lframe_capture(cameras, frames=20)
    wand = simwand.wand_capture(cameras, simwand.WandSpec(frames=300, seed=6))
    ids = tuple(c.id for c in cameras)
    return cameras, frame_sets(ids, lframe.centroids + wand.centroids), wand


def test_the_arguments_are_checked_and_name_what_is_wrong(tmp_path):
    r = live.request({"seconds": 12}, directory=tmp_path)
    assert r.seconds == 12.0 and r.output.parent == tmp_path and r.output.name.startswith("calibration-wand-")
    assert r.report == r.output.with_name(r.output.stem + "-report") and r.wand.offsets_mm == (0.0, 150.0, 500.0)
    np.testing.assert_array_equal(r.lframe_mm, simwand.DEFAULT_LFRAME_MM)
    r = live.request(
        {"seconds": 1.5, "output": str(tmp_path / "c.toml"), "wand_mm": "0, 500", "lframe_mm": "none", "refine": True},
        directory=tmp_path,
    )
    assert r.wand.offsets_mm == (0.0, 500.0) and r.lframe_mm is None and r.refine
    assert r.describe()["lframe_mm"] is None and r.describe()["wand_mm"] == [0.0, 500.0]
    for args, message in [
        ({"seconds": 0}, "seconds: expected more than 0 and at most 600"),
        ({"seconds": 601}, "seconds: expected more than 0"),
        ({"seconds": 5, "output": str(tmp_path / "nowhere" / "c.toml")}, "the folder .*nowhere"),
        ({"seconds": 5, "output": str(tmp_path)}, "is a folder"),
        ({"seconds": 5, "wand_mm": "0,500,150"}, "wand_mm: wand: expected 2 or 3 increasing"),
        ({"seconds": 5, "wand_mm": "0;150"}, "wand_mm: expected numbers separated by commas"),
        ({"seconds": 5, "lframe_mm": "0,0,7;400,0,7"}, "lframe_mm: expected 3 or more markers"),
        ({"seconds": 5, "lframe_mm": "0,0,7;400,0;0,300,7"}, "lframe_mm: expected 3 or more"),
        ({"seconds": 5, "lframe_mm": "0,0,nan;1,0,0;0,1,0"}, "lframe_mm: expected finite"),
        ({"seconds": 5, "warn_px": 0}, "warn_px: expected more than 0"),
    ]:
        with pytest.raises(RequestError, match=message) as e:
            live.request(args, directory=tmp_path)
        assert e.value.code == "bad-args" and str(e.value).startswith("calibrate-wand: ")


def test_the_capture_keeps_its_seconds_and_counts_samples_and_coverage(tmp_path, rig_capture):
    cameras, sets, wand = rig_capture
    request = live.request({"seconds": 2.0}, directory=tmp_path)
    start = START_NS + 5 * PERIOD_NS  # the first 5 frame sets came before the capture began
    capture = live.WandCapture(request, cameras, run=3, start_ns=start)
    for fs in sets[:100]:
        capture.add(fs)
    early = capture.progress("capturing", START_NS + 100 * PERIOD_NS)
    for fs in sets[100:]:
        capture.add(fs)
    assert capture.frames == list(range(5, 205)) and capture.over(start + 2 * 10**9)
    assert not capture.over(start + 2 * 10**9 - 1)
    p = capture.progress("capturing", start + 2 * 10**9)
    assert (p.run, p.frames, p.seconds, p.elapsed_s) == (3, 200, 2.0, 2.0)
    # The same counts as labelling the whole capture at once, wand markers in the cells, the L-frame's 20 frames.
    expected = label(
        Wand(simwand.DEFAULT_WAND_MM),
        cameras,
        np.arange(200),
        [[fs_c.raw_px for fs_c in fs.centroids] for fs in sets[5:205]],
    ).seen.sum(axis=0)
    for c, cam in enumerate(cameras):
        got = p.cameras[cam.id]
        assert got.samples == expected[c] and got.cells.sum() == 3 * got.samples and got.cells.shape == (6, 8)
        assert got.lframe == sum(len(fs.centroids[c]) == 4 for fs in sets[5:205]) == 15
        assert early.cameras[cam.id].samples <= got.samples
    assert 0 < min(c.coverage for c in p.cameras.values()) and max(c.coverage for c in p.cameras.values()) <= 1
    # The top rows of a camera's image see the wand where it projects there.
    uv = cameras[0].project(wand.markers_mm[:185].reshape(-1, 3))
    assert (p.cameras["cam0"].cells[0].sum() > 0) == bool((uv[:, 1] < 1024 / 6).any())


def test_solve_writes_a_calibration_in_the_lframes_frame_and_the_report(tmp_path, rig_capture):
    cameras, sets, _ = rig_capture
    request = live.request({"seconds": 10.0, "output": str(tmp_path / "live.toml")}, directory=tmp_path)
    capture = live.WandCapture(request, cameras, run=1, start_ns=START_NS)
    for fs in sets:
        capture.add(fs)
    result = live.solve(request, cameras, capture.frames, capture.centroids)
    found = calfile.load(tmp_path / "live.toml")
    centres, angles = pose_errors(cameras, list(found.cameras))
    assert centres.max() < 2.0 and angles.max() < 0.05, (centres, angles)
    assert found.gcs.up == "+Z" and found.provenance.method == "wand"
    assert result["path"] == str(tmp_path / "live.toml") and result["frames"] == 320
    assert sorted(result["files"]) == ["coverage.png", "report.txt", "rig-side.png", "rig-top.png"]
    assert all((tmp_path / "live-report" / name).is_file() for name in result["files"])
    assert abs(result["wand_mean_mm"] - 500.0) < 0.1 and result["wand_sd_mm"] < 0.3
    assert result["lframe_frames"] == 20 and result["lframe_rms_mm"] < 0.5
    assert set(result["cameras"]) == {c.id for c in cameras}
    assert all(c["rms_px"] < 0.3 and c["samples"] > 200 for c in result["cameras"].values())


def test_solve_errors_name_the_problem(tmp_path, rig_capture):
    cameras, sets, _ = rig_capture
    request = live.request({"seconds": 10.0, "output": str(tmp_path / "x.toml")}, directory=tmp_path)
    frames = [fs.frame for fs in sets]
    centroids = [[c.raw_px for c in fs.centroids] for fs in sets]
    with pytest.raises(CalibrationError, match="no frame set came during the capture"):
        live.solve(request, cameras, [], [])
    blind = [[np.zeros((0, 2)) if c == 3 else uv for c, uv in enumerate(frame)] for frame in centroids]
    with pytest.raises(CalibrationError, match=r"too few wand samples in 320 frame sets: cam3 0 \(each camera"):
        live.solve(request, cameras, frames, blind)
    with pytest.raises(CalibrationError, match="L-frame: no frame set in which two or more cameras saw 4 markers"):
        live.solve(request, cameras, frames[20:], centroids[20:])
    other = live.request(
        {"seconds": 10.0, "output": str(tmp_path / "x.toml"), "lframe_mm": "0,0,7;500,0,7;0,200,7;0,900,7"},
        directory=tmp_path,
    )
    with pytest.raises(CalibrationError, match="L-frame: its 4 markers were not found in any of the 20 frames"):
        live.solve(other, cameras, frames, centroids)
    refine = live.request({"seconds": 10.0, "output": str(tmp_path / "x.toml"), "refine": True}, directory=tmp_path)
    with pytest.raises(CalibrationError, match="refine: there is no running calibration"):
        live.solve(refine, cameras, frames, centroids)
    assert not (tmp_path / "x.toml").exists()
    assert live.failure(CalibrationError("L-frame: gone")) == "L-frame: gone"
    assert live.failure(ZeroDivisionError("division by zero")) == "internal error: ZeroDivisionError: division by zero"
