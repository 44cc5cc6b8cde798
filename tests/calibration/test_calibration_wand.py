"""Wand calibration on the simulator: labelling, initialisation, the ground frame, the command (fast), and the
accuracy, robustness and refinement targets of the 8-camera rig (slow)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from wand_support import angle_deg, pose_errors, relative_errors, ring, samples

from mocapd.daemon.calibration import extrinsics, ground, report, wandcal
from mocapd.daemon.calibration.wand import Wand, label
from mocapd.daemon.cli import main as cli
from mocapd.daemon.cli.reconstruct import write_centroids
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile
from mocapd.sim import wand as simwand

LFRAME = np.array(simwand.DEFAULT_LFRAME_MM)


def test_wand_geometry():
    assert Wand((0.0, 150.0, 500.0)).length_mm == 500.0
    assert not Wand((0.0, 150.0, 500.0)).ambiguous
    assert Wand((0.0, 250.0, 500.0)).ambiguous and Wand((0.0, 500.0)).ambiguous
    for bad in ((0.0,), (0.0, 500.0, 300.0), (0.0, 1.0, 2.0, 3.0), (0.0, float("nan"))):
        with pytest.raises(CalibrationError, match="2 or 3 increasing"):
            Wand(bad)


def test_labels_follow_the_markers():
    """A 3-marker asymmetric wand is labelled by the image alone, in every camera-frame that saw exactly 3
    centroids; a frame with a stray point in place of a marker is left out."""
    cameras = ring(4)
    spec = simwand.WandSpec(frames=300, noise_px=0.1)
    found, capture = samples(cameras, spec)
    truth = np.stack([c.project(capture.markers_mm.reshape(-1, 3)).reshape(300, 3, 2) for c in cameras], axis=1)
    seen = found.seen
    assert seen.mean() > 0.8
    assert np.abs(found.uv[seen] - truth[seen]).max() < 1.0
    counts = np.array([[len(capture.centroids[f][c]) for c in range(4)] for f in range(300)])
    assert np.array_equal(seen, counts == 3)
    stray = [[np.array([[100.0, 100.0], [600.0, 100.0], [300.0, 900.0]])]]
    assert not label(Wand((0.0, 150.0, 500.0)), cameras[:1], np.array([0]), stray).seen.any()


def test_initialisation_from_nothing():
    """The chained essential matrices give every camera within a fraction of a degree and a few cm of the truth
    (seen from the root camera), with no guess, and with a 2-marker wand the end order consistent in every camera."""
    cameras = ring(5)
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in cameras]
    for offsets in ((0.0, 150.0, 500.0), (0.0, 500.0)):
        found, capture = samples(cameras, simwand.WandSpec(frames=400, offsets_mm=offsets, seed=3))
        chained, resolved, root = extrinsics.initialise(found, blind)
        centres, angles = relative_errors(cameras, chained, root)
        assert angles.max() < 0.5 and centres.max() < 50.0, (offsets, angles, centres)
        if len(offsets) == 2:
            truth = np.stack([c.project(capture.markers_mm.reshape(-1, 3)).reshape(400, 2, 2) for c in cameras], axis=1)
            seen = resolved.seen
            same = np.linalg.norm(resolved.uv - truth, axis=3).max(axis=2) < 1.0
            flipped = np.linalg.norm(resolved.uv[:, :, ::-1] - truth, axis=3).max(axis=2) < 1.0
            # per frame, every camera agrees with the truth's order, or every camera has it reversed
            agree = np.where(seen, same, True).all(axis=1) | np.where(seen, flipped, True).all(axis=1)
            assert agree.mean() > 0.99


def test_a_camera_that_shares_no_frames_is_named():
    cameras = ring(4)
    found, _ = samples(cameras, simwand.WandSpec(frames=200))
    uv = found.uv.copy()
    uv[:, 2] = np.nan
    with pytest.raises(CalibrationError, match="cameras cam2: no camera shares 60 or more consistent wand marker"):
        extrinsics.initialise(dataclasses.replace(found, uv=uv), cameras)


def test_lframe_sets_the_gcs():
    """Cameras in an arbitrary frame (rotated, shifted) come back to the GCS from the L-frame alone, within the
    issue's targets with 4 cameras (its noise alone tilts the frame by about 0.01°: 1 mm at 4.5 m)."""
    cameras = ring(4)
    capture = simwand.lframe_capture(cameras, frames=50, noise_px=0.1)
    R, _ = cv2.Rodrigues(np.array([0.3, -1.2, 2.0]))
    shifted = ground.transform(cameras, R, np.array([500.0, -2000.0, 300.0]))
    grounded = ground.lframe(shifted, capture.centroids, LFRAME)
    centres, angles = pose_errors(cameras, grounded.cameras)
    assert centres.max() < 2.0 and angles.max() < 0.05
    assert grounded.frames == 50 and grounded.residual_mm < 0.2
    assert np.abs(grounded.markers_mm - LFRAME).max() < 0.5
    with pytest.raises(CalibrationError, match="not found in any of the 50 frames"):
        ground.lframe(shifted, capture.centroids, LFRAME * 1.1)
    square = np.array([[0.0, 0, 0], [500, 0, 0], [0, 500, 0], [500, 500, 0]])
    with pytest.raises(CalibrationError, match="cannot be told apart"):
        ground.lframe(shifted, capture.centroids, square)


def _rig_files(tmp_path, cameras, spec):
    capture = simwand.wand_capture(cameras, spec)
    write_centroids(tmp_path / "wand.csv", [c.id for c in cameras], range(spec.frames), capture.centroids)
    lframe = simwand.lframe_capture(cameras, frames=50)
    write_centroids(tmp_path / "lframe.csv", [c.id for c in cameras], range(50), lframe.centroids)
    (tmp_path / "lframe-geometry.csv").write_text(
        "id,x,y,z\n" + "".join(f"m{i},{x},{y},{z}\n" for i, (x, y, z) in enumerate(LFRAME))
    )
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in cameras]
    calfile.save(calfile.Calibration(tuple(blind)), tmp_path / "intrinsics.toml")
    return [
        str(tmp_path / "wand.csv"),
        "--intrinsics",
        str(tmp_path / "intrinsics.toml"),
        "--wand",
        "0,150,500",
        "--lframe",
        str(tmp_path / "lframe.csv"),
        "--lframe-geometry",
        str(tmp_path / "lframe-geometry.csv"),
    ]


def test_the_command(tmp_path, capsys):
    """``mocapd calibrate wand`` from CSV files: the calibration in the GCS, the summary, the report files."""
    cameras = ring(4)
    argv = _rig_files(tmp_path, cameras, simwand.WandSpec(frames=400, seed=5))
    out = tmp_path / "rig.toml"
    assert cli.main(["calibrate", "wand", *argv, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "wand length 500.0" in printed and "L-frame fitted" in printed and "initialisation" in printed
    calibration = calfile.load(out)
    assert calibration.ids == tuple(c.id for c in cameras)
    assert calibration.gcs.up == "+Z" and calibration.provenance.method == "wand"
    centres, angles = pose_errors(cameras, list(calibration.cameras))
    assert centres.max() < 2.0 and angles.max() < 0.05
    assert all(c.rms_px < 0.2 for c in calibration.cameras)
    folder = tmp_path / "rig-report"
    for name in ("report.txt", "rig-top.png", "rig-side.png", "coverage.png"):
        assert (folder / name).stat().st_size > 0
    assert cv2.imread(str(folder / "coverage.png")).shape[1] == 4 * (report.TILE_PX + 8)


def test_command_errors(tmp_path, capsys):
    cameras = ring(4)
    argv = _rig_files(tmp_path, cameras, simwand.WandSpec(frames=50))
    out = str(tmp_path / "x.toml")
    assert cli.main(["calibrate", "wand", *argv[:-2], "--out", out]) == 1
    assert "--lframe and --lframe-geometry go together" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("camera,frame,u_px,v_px\ncam9,0,1.0,2.0\n")
    assert cli.main(["calibrate", "wand", str(tmp_path / "bad.csv"), *argv[1:], "--out", out]) == 1
    assert "bad.csv: line 2: camera 'cam9' is not in the calibration" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["calibrate", "wand", *argv[:3], "--wand", "500", "--out", out])
    assert "expected the wand's marker positions" in capsys.readouterr().err


def _check_accuracy(cameras, result, sigma_px):
    centres, angles = pose_errors(cameras, list(result.calibration.cameras))
    lengths = result.lengths_mm[np.isfinite(result.lengths_mm)]
    ratio = result.adjustment.rms_px / result.adjustment.noise_floor_px(sigma_px)
    assert centres.max() < 2.0, centres
    assert angles.max() < 0.05, angles
    assert np.std(lengths) <= 0.3 and abs(np.mean(lengths) - 500.0) < 0.1
    assert abs(ratio - 1) <= 0.1, ratio
    return centres, angles


@pytest.mark.slow
def test_accuracy_from_nothing():
    """8 cameras, 2000 wand frames, σ = 0.1 px, no extrinsics: the issue's accuracy targets."""
    cameras = ring(8)
    found, _ = samples(cameras, simwand.WandSpec(frames=2000, noise_px=0.1))
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in cameras]
    lframe = simwand.lframe_capture(cameras, frames=50)
    result = wandcal.calibrate(blind, found, lframe=(lframe.centroids, LFRAME))
    _check_accuracy(cameras, result, 0.1)
    assert not report.build(result).warnings or all("covered only" in w for w in report.build(result).warnings)


@pytest.mark.slow
def test_robust_to_wrong_detections_and_a_corner_camera():
    """5 % of the marker observations replaced by stray points, and one camera that sees only a corner."""
    cameras = ring(8, corner=True)
    found, _ = samples(cameras, simwand.WandSpec(frames=2000, noise_px=0.1, wrong=0.05, seed=1))
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in cameras]
    lframe = simwand.lframe_capture(cameras, frames=50)
    result = wandcal.calibrate(blind, found, lframe=(lframe.centroids, LFRAME))
    _check_accuracy(cameras, result, 0.1)
    warnings = report.build(result).warnings
    assert any(w.startswith("camera cam7: only") for w in warnings)


@pytest.mark.slow
def test_refine_finds_a_bumped_camera_and_the_intrinsics():
    """An earlier calibration in which camera 3 has since turned by 10° and moved 40 mm, and every focal length
    is 1 % off: refining with new wand data and the intrinsics puts it back, in the earlier frame, and names it."""
    cameras = ring(8)
    R, _ = cv2.Rodrigues(np.radians([10.0, 0.0, 0.0]))
    earlier = list(cameras)
    earlier[3] = dataclasses.replace(cameras[3], R=R @ cameras[3].R, t_mm=R @ cameras[3].t_mm + [40.0, 0, 0])
    found, _ = samples(cameras, simwand.WandSpec(frames=1000, noise_px=0.1, seed=2))
    guess = [dataclasses.replace(c, K=c.K * np.array([[1.01], [1.01], [1]])) for c in cameras]
    result = wandcal.calibrate(guess, found, refine_from=calfile.Calibration(tuple(earlier)), refine_intrinsics=True)
    assert list(result.moved) == ["cam3"]
    assert abs(result.moved["cam3"][1] - 10.0) < 0.1
    centres, angles = pose_errors(cameras, list(result.calibration.cameras))
    assert centres.max() < 2.0 and angles.max() < 0.05
    focal = np.array([c.K[0, 0] for c in result.calibration.cameras])
    assert np.abs(focal / 1200.0 - 1).max() < 1e-3
    assert angle_deg(result.calibration.cameras[3].R, cameras[3].R) < 0.05


def test_a_recorded_session_is_read_as_the_same_capture(tmp_path):
    """``mocapd calibrate wand SESSION``: the frame sets of a recording give the same frames and observed centroids
    as the centroid CSV of the same capture."""
    from mocapd.daemon.cli.calibrate.wand import read_input
    from mocapd.daemon.io.record.session import Manifest, SessionWriter
    from mocapd.daemon.stages.assemble import FrameSet
    from mocapd.daemon.stages.detect import Centroids

    cameras = ring(3)
    ids = tuple(c.id for c in cameras)
    capture = simwand.wand_capture(cameras, simwand.WandSpec(frames=30, seed=2))
    write_centroids(tmp_path / "wand.csv", ids, range(30), capture.centroids)
    writer = SessionWriter(tmp_path / "session", Manifest(cameras=ids, rate_hz=100.0))
    for f, per_camera in enumerate(capture.centroids):
        members = []
        for cid, uv in zip(ids, per_camera):
            n = len(uv)
            c = Centroids(
                cid,
                f + 1,
                f,
                10**9 + f * 10**7,
                10**9 + f * 10**7,
                uv + 0.5,
                uv,
                np.zeros(n),
                np.zeros(n),
                np.ones(n),
                np.zeros(n, np.uint8),
            )
            writer.write_centroids(c)
            members.append(c)
        writer.write_frame_set(
            FrameSet(f, 1, f, f * 10_000, 10**9 + f * 10**7, 10**9 + f * 10**7 + 1, ids, tuple(members)), []
        )
    writer.close()
    intrinsics = calfile.Calibration(tuple(cameras))
    frames_csv, centroids_csv = read_input(tmp_path / "wand.csv", intrinsics)
    frames, centroids = read_input(tmp_path / "session", intrinsics)
    assert list(frames) == list(frames_csv) == list(range(30))
    for a, b in zip(centroids, centroids_csv):
        assert all(np.allclose(x, y) for x, y in zip(a, b))
    with pytest.raises(CalibrationError, match="no camera cam9"):
        read_input(tmp_path / "session", calfile.Calibration((dataclasses.replace(cameras[0], id="cam9"),)))
