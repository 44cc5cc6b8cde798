"""Importers: DLTdv / vaila coefficient files, Qualisys QTM exports, caliscope / anipose TOML."""

from __future__ import annotations

import csv
import tomllib

import cv2
import numpy as np
import pytest
from calibration_support import FIXTURES, fixture_json
from conftest import shared_file

from mocapd.daemon.calibration import importers
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig import dlt

QCA = FIXTURES / "pose2sim_Calib.qca.txt"
SCENE = FIXTURES / "pose2sim_Calib_scene_ec32f66.toml"
CALISCOPE = FIXTURES / "caliscope_camera_array.toml"


def test_vaila_dlt3d_files():
    paths = [shared_file(f"vaila_dlt3d_8cam/dlt3d/c0{i}_markers_1_line.dlt3d") for i in range(1, 9)]
    published = [np.loadtxt(p, delimiter=",", skiprows=1)[1:] for p in paths]
    np.testing.assert_array_equal(importers.read_dlt_coefficients(paths[1])[0], published[1])
    calibration = importers.read_dlt(paths, (1920, 1080), unit="m")
    assert calibration.ids == tuple(f"c0{i}_markers_1_line" for i in range(1, 9))
    assert calibration.provenance.method == "import-dlt" and calibration.gcs.up == "unknown"
    xyz_m = np.loadtxt(shared_file("vaila_dlt3d_8cam/ref3d/ref3d_realworld.csv"), delimiter=",")
    for camera, L in zip(calibration.cameras, published):  # the same image points from mm as from metres
        np.testing.assert_allclose(camera.project(xyz_m * 1000), dlt.project(L, xyz_m), atol=1e-6)


def test_dltdv_columns_of_real_cameras_in_cm(tmp_path):
    """DLTdv's layout (11 rows, a column per camera) with two cameras from the normalised DLT of BMC's cube (cm),
    imported as mm."""
    data = fixture_json("bmc_dlt_cube_4views.json")
    xyz_cm = np.array(data["xyz"], float)
    L = np.stack([dlt.calibrate(xyz_cm, np.array(uv, float)).L for uv in data["uv"][:2]])
    path = tmp_path / "cube_DLTcoefs.csv"
    np.savetxt(path, L.T, delimiter=",", fmt="%.17g")
    read = importers.read_dlt_coefficients(path)
    assert len(read) == 2
    np.testing.assert_array_equal(read[1], L[1])
    calibration = importers.read_dlt([path], {"a": (2048, 1536), "b": (2048, 1536)}, unit="cm", ids=["a", "b"])
    for camera, coefficients in zip(calibration.cameras, L):
        np.testing.assert_allclose(camera.project(xyz_cm * 10), dlt.project(coefficients, xyz_cm), atol=1e-7)
    with pytest.raises(CalibrationError, match="no resolution"):
        importers.read_dlt([path], {"a": (1, 1)}, ids=["a", "b"])
    with pytest.raises(CalibrationError, match="2 cameras"):
        importers.read_dlt([path], (1, 1), ids=["a"])
    with pytest.raises(CalibrationError, match="unknown length unit"):
        importers.read_dlt([path], (1, 1), unit="inch")


@pytest.mark.parametrize(
    "text, message",
    [
        ("1,2,3\n4,5,6\n", "expected 11 rows"),
        ("frame,L1\n0,1\n", "rows of 12 numbers"),
        ("frame,L1,L2,L3,L4,L5,L6,L7,L8,L10,L11,L11\n0" + ",nan" * 11 + "\n", "no row without NaN"),
        (
            "frame,L1,L2,L3,L4,L5,L6,L7,L8,L10,L11,L11\n0" + ",1" * 11 + "\n1" + ",2" * 11 + "\n",
            "different calibrations",
        ),
        ("a,b\n" * 11, "numbers only"),
    ],
)
def test_bad_dlt_files(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        importers.read_dlt_coefficients(path)


def test_qtm_export():
    calibration = importers.read_qca(QCA)
    assert calibration.ids == ("cam01", "cam02", "cam03", "cam04")
    first = calibration.cameras[0]
    assert first.resolution == (1088, 1920)
    np.testing.assert_allclose(
        first.K, [[107599.671875 / 64, 0, 34110.316406 / 64], [0, 107588.828125 / 64, 60680.792969 / 64], [0, 0, 1]]
    )
    np.testing.assert_array_equal(first.dist, [-0.046183, 0.139983, 0.000608, 0.00069, 0.0])
    np.testing.assert_allclose(first.center_mm, [1460.2323709212087, -1909.1590482454608, 1896.5058524092062])
    assert "0.402" in calibration.provenance.notes and first.rms_px is None
    for camera in calibration.cameras:  # each camera sees the middle of the capture volume
        u, v = camera.project(np.array([[0.0, 0.0, 1000.0]]))[0]
        assert 0 < u < camera.resolution[0] and 0 < v < camera.resolution[1]
        assert camera.center_mm[2] > 1500


def test_qtm_export_agrees_with_pose2sims_own_calibration_of_the_same_cameras():
    """Pose2Sim calibrated the demo's four cameras again (checkerboard intrinsics, extrinsics from scene points):
    the same positions within 15 cm, orientations within 3°, focal lengths within 1 %, and k1 taken unscaled."""
    qtm, scene = importers.read_qca(QCA), importers.read_camera_toml(SCENE)
    assert scene.provenance.method == "import-anipose"
    for a, b in zip(qtm.cameras, scene.cameras):
        assert np.linalg.norm(a.center_mm - b.center_mm) < 150
        angle = np.degrees(np.arccos(np.clip((np.trace(a.R @ b.R.T) - 1) / 2, -1, 1)))
        assert angle < 3
        assert abs(a.K[0, 0] / b.K[0, 0] - 1) < 0.01
        assert a.dist[0] / b.dist[0] == pytest.approx(1, abs=0.5)  # k1: −0.046 against −0.031 to −0.053,
        assert abs(a.dist[0] / 64) < 0.1 * abs(b.dist[0])  # where a 64th of QTM's figure would be −0.0007


def test_bad_qtm_exports(tmp_path):
    path = tmp_path / "bad.qca.txt"
    path.write_text("<calibration><cameras>")
    with pytest.raises(ConfigError, match="not a readable QTM"):
        importers.read_qca(path)
    text = QCA.read_text()
    path.write_text(text.replace('viewrotation="0"', 'viewrotation="90"', 1))
    with pytest.raises(CalibrationError, match="viewrotation 90"):
        importers.read_qca(path)
    path.write_text(text.replace(' focalLengthU="107599.671875"', "", 1))
    with pytest.raises(ConfigError, match="camera cam01: intrinsic: missing the attribute focalLengthU"):
        importers.read_qca(path)
    path.write_text(text.replace('active="1"', 'active="0"'))
    with pytest.raises(ConfigError, match="no active camera"):
        importers.read_qca(path)


def stored_stereo_points(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("camera_array", [CALISCOPE, "shared"])
def test_caliscope_import_projects_as_cv2_does(camera_array):
    if camera_array == "shared":
        camera_array = shared_file("caliscope_4cam_charuco/camera_array.toml")
    calibration = importers.read_camera_toml(camera_array)
    raw = tomllib.loads(camera_array.read_text())["cameras"]
    assert calibration.ids == ("0", "1", "2", "3") and calibration.provenance.method == "import-caliscope"
    xyz_m = np.random.default_rng(0).uniform([-0.3, -0.3, 0.5], [0.5, 0.5, 1.5], (200, 3))
    for camera in calibration.cameras:
        c = raw[camera.id]
        assert camera.rms_px == c["error"]
        expected = cv2.projectPoints(
            xyz_m,
            cv2.Rodrigues(np.array(c["rotation"]))[0],
            np.array(c["translation"]),
            np.array(c["matrix"]),
            np.array(c["distortions"]),
        )[0].reshape(-1, 2)
        front = camera.depth_mm(xyz_m * 1000) > 0
        np.testing.assert_allclose(camera.project(xyz_m * 1000)[front], expected[front], atol=1e-7)


def _stored_point_medians() -> dict[str, float]:
    calibration = importers.read_camera_toml(shared_file("caliscope_4cam_charuco/camera_array.toml"))
    rows = stored_stereo_points(shared_file("caliscope_4cam_charuco/stereotriangulated_points.csv"))
    errors: dict[str, list[float]] = {c: [] for c in calibration.ids}
    for side in "AB":
        for camera in calibration.cameras:
            mine = [r for r in rows if r[f"cam_id_{side}"] == camera.id]
            if not mine:
                continue
            xyz = np.array([[float(r[k]) for k in ("x_pos", "y_pos", "z_pos")] for r in mine]) * 1000
            uv = np.array([[float(r[f"x_{side}"]), float(r[f"y_{side}"])] for r in mine])
            errors[camera.id] += np.linalg.norm(camera.project(xyz) - uv, axis=1).tolist()
    return {c: float(np.median(e)) for c, e in errors.items()}


def test_caliscope_stored_points_reproject_under_a_pixel_in_cameras_0_and_1():
    medians = _stored_point_medians()
    assert medians["0"] < 1.0 and medians["1"] < 1.0, medians


@pytest.mark.xfail(
    strict=True,
    reason="caliscope's stored stereotriangulated points reproject through its "
    "camera_array.toml with medians of 1.03 px (camera 2) and 3.12 px (camera 3), with cv2 as with "
    "mocapd: they are its pairwise stereo estimates, not the final calibration's points "
    "(mocapd's own N-camera triangulation of the same detections: 0.36-0.52 px in every camera)",
)
def test_caliscope_stored_points_reproject_under_a_pixel_in_cameras_2_and_3():
    medians = _stored_point_medians()
    assert medians["2"] < 1.0 and medians["3"] < 1.0, medians


def test_bad_camera_toml(tmp_path):
    path = tmp_path / "cams.toml"
    path.write_text("[cam_1]\nmatrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\nsize = [10, 10]\n")
    with pytest.raises(ConfigError, match="cam_1: missing the key 'distortions'"):
        importers.read_camera_toml(path)
    path.write_text(SCENE.read_text().replace("fisheye = false", "fisheye = true", 1))
    with pytest.raises(CalibrationError, match="fisheye"):
        importers.read_camera_toml(path)
    path.write_text("[metadata]\nerror = 0.0\n")
    with pytest.raises(ConfigError, match="no camera table"):
        importers.read_camera_toml(path)
    path.write_text("[cameras.0\n")
    with pytest.raises(ConfigError, match="not a readable TOML"):
        importers.read_camera_toml(path)
    path.write_text(CALISCOPE.read_text().replace("ignore = false", "ignore = true", 1))
    assert importers.read_camera_toml(path).ids == ("1", "2", "3")
