"""The calibration file: round trip, hand-written forms (dlt only, K R t only), other tools' keys, validation
messages."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from calibration_support import random_points, random_rig

from mocapd.daemon.core import config
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig import calfile, dlt
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.rig.cameras import Camera, decompose

DLT_ONLY = """
[[camera]]
id = "left"
resolution = [1920, 1080]
dlt = {dlt}
"""

KRT_ONLY = """
[gcs]
origin = "the force plate's corner"

[[camera]]
id = "right"
resolution = [1280, 1024]
K = [[1200.0, 0.0, 639.5], [0.0, 1200.0, 511.5], [0.0, 0.0, 1.0]]
R = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
t = [0.0, 1000.0, 4000.0]
dist = [-0.1, 0.02, 0.0, 0.0]
"""


def sample_calibration() -> Calibration:
    rng = np.random.default_rng(0)
    cameras = random_rig(rng, 3, skew=True, dist=True)
    with_lens = Camera.from_dlt(
        "dlt cam", (640, 480), cameras[0].dlt, lens=np.array([-4e-7, 0, 0, 1e-6, 0]), rms_px=0.31
    )
    return Calibration(
        tuple(cameras) + (with_lens,),
        GCS(origin="lab corner"),
        Provenance(
            method="dlt-normalized",
            date="2025-06-01T10:00:00+00:00",
            software="mocapd test",
            sources=("a.csv", "b.csv"),
            notes='a "quoted" note',
            residuals_px={"cam0": {"p1": 0.25, "point 2": 1.5}, "dlt cam": {"p1": 0.1}},
        ),
    )


def calfile_warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == calfile.__name__ and r.levelno == logging.WARNING]


def test_round_trip_is_exact(tmp_path, caplog):
    original = sample_calibration()
    path = tmp_path / "calibration.toml"
    calfile.save(original, path)
    loaded = calfile.load(path)
    assert calfile_warnings(caplog) == []  # the writer writes no key that the reader leaves out
    assert loaded.ids == original.ids
    for a, b in zip(original.cameras, loaded.cameras):
        assert a.resolution == b.resolution and a.rms_px == b.rms_px
        for name in ("K", "R", "t_mm", "dist"):
            np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
        assert (a.lens is None) == (b.lens is None)
    np.testing.assert_array_equal(loaded.cameras[-1].lens, original.cameras[-1].lens)
    assert loaded.gcs == original.gcs
    assert loaded.provenance.method == "dlt-normalized" and loaded.provenance.sources == ("a.csv", "b.csv")
    assert loaded.provenance.notes == 'a "quoted" note'
    assert dict(loaded.provenance.residuals_px["cam0"]) == {"p1": 0.25, "point 2": 1.5}
    assert calfile.dumps(loaded) == calfile.dumps(original)
    text = path.read_text()
    assert "Lengths in mm" in text and "[[camera]]" in text and "[provenance.residuals_px.cam0]" in text


def test_dlt_only_file_derives_k_r_t():
    camera = random_rig(np.random.default_rng(1), 1, skew=True)[0]
    loaded = calfile.loads(DLT_ONLY.format(dlt=config.toml_value(camera.dlt)), source="hand.toml")
    c = loaded.camera("left")
    K, R, t = decompose(dlt.to_matrix(camera.dlt))
    np.testing.assert_array_equal(c.K, K)
    np.testing.assert_array_equal(c.R, R)
    np.testing.assert_array_equal(c.t_mm, t)
    xyz = random_points(np.random.default_rng(2), 10)
    np.testing.assert_allclose(c.project(xyz), camera.project(xyz), atol=1e-7)
    assert loaded.gcs.up == "+Z" and loaded.gcs.anterior == "+Y" and loaded.provenance.method == "unknown"


def test_k_r_t_only_file_derives_the_dlt():
    loaded = calfile.loads(KRT_ONLY, source="hand.toml")
    c = loaded.cameras[0]
    assert c.distorted and loaded.gcs.origin == "the force plate's corner"
    np.testing.assert_allclose(c.center_mm, [0.0, -4000.0, 1000.0])
    np.testing.assert_allclose(dlt.project(c.dlt, np.array([[0.0, 0.0, 1000.0]])), [[639.5, 511.5]])
    np.testing.assert_allclose(loaded.P[0], c.K @ np.column_stack([c.R, c.t_mm]))
    np.testing.assert_allclose(loaded.P[0, 2] @ [0.0, 0.0, 1000.0, 1.0], 4000.0)  # the last row gives the depth
    both = KRT_ONLY + f"dlt = {config.toml_value(c.dlt)}\n"
    np.testing.assert_array_equal(calfile.loads(both, source="both.toml").cameras[0].K, c.K)


def test_keys_of_other_tools_are_left_out_with_one_warning(caplog):
    # as another tool writes it: units at the top, each camera's position (mm) and Rodrigues rotation, OpenCV's k1
    other = 'units = "mm"\n' + KRT_ONLY.replace(
        "dist =", "position = [0.0, -4000.0, 1000.0]\nrotation = [1.5708, 0.0, 0.0]\nk1 = -0.1\ndist ="
    )
    loaded = calfile.loads(other, source="cal.toml")
    assert calfile_warnings(caplog) == [
        "cal.toml: ignoring keys mocapd does not use: units, camera[0].position, camera[0].rotation, camera[0].k1"
    ]
    plain = calfile.loads(KRT_ONLY, source="plain.toml")
    assert calfile.dumps(loaded) == calfile.dumps(plain)


def test_ignored_keys_are_named_when_the_file_then_fails(caplog):
    # a swap in a three-letter key is no near miss (config.NEAR_MISS): dtl is ignored, and the warning says so
    with pytest.raises(ConfigError, match=r"rig.toml: camera\[0\]: expected dlt"):
        calfile.loads('[[camera]]\nid = "a"\nresolution = [640, 480]\ndtl = []\n', source="rig.toml")
    assert calfile_warnings(caplog) == ["rig.toml: ignoring keys mocapd does not use: camera[0].dtl"]


def test_origin_in_a_principal_plane_is_written_without_dlt():
    camera = Camera(
        "origin",
        (640, 480),
        np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]]),
        np.eye(3),
        np.array([10.0, 20.0, 0.0]),
    )
    with pytest.raises(CalibrationError, match="principal plane"):
        camera.dlt
    text = calfile.dumps(Calibration((camera,)))
    assert "no dlt" in text
    np.testing.assert_array_equal(calfile.loads(text, source="x").cameras[0].t_mm, camera.t_mm)


@pytest.mark.parametrize(
    "text, message",
    [
        ("version = 1\n", "top level: no [[camera]] table"),
        ('version = 2\n[[camera]]\nid = "a"\nresolution = [1, 1]\n', "version: expected one of 1"),
        ('[[camera]]\nid = "a"\nresolution = [640, 480]\n', "camera[0]: expected dlt"),
        ('[[camera]]\nid = "a"\nresolution = [640, 480]\ndlt = [1.0, 2.0]\n', "camera[0]: dlt: expected the 11"),
        (
            '[[camera]]\nid = "a"\nresolution = [0, 480]\ndlt = []\n',
            "camera[0].resolution: expected an integer > 0, got 0",
        ),
        (KRT_ONLY.replace("dist =", "dsit ="), "camera[0].dsit: unknown key (did you mean 'dist'?)"),
        (
            KRT_ONLY.replace("resolution =", "resolutoin ="),
            "camera[0].resolutoin: unknown key (did you mean 'resolution'?)",
        ),
        (KRT_ONLY.replace("\nt =", "\nT ="), "camera[0].T: unknown key (did you mean 't'?)"),
        (KRT_ONLY.replace("K =", "k ="), "camera[0].k: unknown key (did you mean 'K'?)"),
        (KRT_ONLY.replace("origin =", "orgin ="), "gcs.orgin: unknown key (did you mean 'origin'?)"),
        ("Version = 1\n" + KRT_ONLY, "Version: unknown key (did you mean 'version'?)"),
        (
            '[[camera]]\nid = "a"\nresolution = [640, 480]\nK = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n',
            "camera[0]: K, R and t go together: R, t missing",
        ),
        ('[[camera]]\nid = "a"\nresolution = [640, 480]\nK = [[1.0, 0.0], [0.0, 1.0]]\n', "camera[0].K: expected"),
        (
            KRT_ONLY.replace("[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]", "[1.0, 0.0, 0.0], [0.0, 0.0, -1.1]"),
            "camera[0]: camera right: R: not a rotation matrix",
        ),
        (KRT_ONLY.replace("dist = [-0.1, 0.02, 0.0, 0.0]", "dist = [-0.1]"), "dist: expected 4, 5, 8, 12 or 14"),
        (KRT_ONLY.replace("dist = [-0.1, 0.02, 0.0, 0.0]", "lens = [1.0]"), "lens: expected the 5 terms"),
        (KRT_ONLY + "rms_px = -1.0\n", "camera[0].rms_px: expected a number >= 0"),
        (KRT_ONLY + KRT_ONLY.split("\n\n")[1], "camera[1]: id 'right' is used by another camera"),
        ('[gcs]\nunits = "m"\n' + KRT_ONLY.split("\n\n")[1], "gcs.units: expected one of 'mm'"),
        ('[gcs]\nup = "+Y"\n' + KRT_ONLY.split("\n\n")[1], "gcs: up (+Y) and anterior (+Y) must be different axes"),
        ('[provenance]\ndate = "yesterday"\n' + KRT_ONLY.split("\n\n")[1], "provenance: date: expected an ISO 8601"),
        ("[[camera]\n", "not valid TOML"),
        (
            KRT_ONLY.replace("t = [0.0, 1000.0, 4000.0]", "t = [0.0, nan, 4000.0]"),
            "camera[0].t[1]: nan is not a finite number",
        ),
        (
            KRT_ONLY.replace("[0.0, 1200.0, 511.5]", "[0.0, -inf, 511.5]"),
            "camera[0].K[1][1]: -inf is not a finite number",
        ),
    ],
)
def test_invalid_files_name_the_file_and_key(text, message):
    with pytest.raises(ConfigError) as error:
        calfile.loads(text, source="rig.toml")
    assert str(error.value).startswith("rig.toml: ")
    assert message in str(error.value)


def test_dlt_and_k_r_t_must_agree():
    text = (
        KRT_ONLY
        + "dlt = "
        + config.toml_value(
            Camera(
                "x",
                (10, 10),
                np.array([[1205.0, 0, 639.5], [0, 1200.0, 511.5], [0, 0, 1]]),
                np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
                np.array([0.0, 1000.0, 4000.0]),
            ).dlt
        )
        + "\n"
    )
    with pytest.raises(
        ConfigError,
        match=r"rig.toml: camera\[0\]: dlt and K, R, t describe different cameras: "
        r"they project points up to 2.66 px apart",
    ):
        calfile.loads(text, source="rig.toml")


def test_missing_file_and_unwritable_path(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        calfile.load(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="cannot write"):
        calfile.save(sample_calibration(), tmp_path / "no" / "such" / "dir.toml")


def test_calibration_lookups():
    calibration = sample_calibration()
    assert calibration.camera("cam1").id == "cam1"
    with pytest.raises(CalibrationError, match="no camera 'cam9'"):
        calibration.camera("cam9")
    with pytest.raises(CalibrationError, match="used twice: cam0"):
        Calibration(calibration.cameras[:1] * 2)
    with pytest.raises(CalibrationError, match="at least one camera"):
        Calibration(())
    xyz = random_points(np.random.default_rng(3), 5)
    projected = calibration.project(xyz)
    assert projected.shape == (4, 5, 2)
    np.testing.assert_allclose(calibration.undistort(projected)[1], pinhole_of(calibration.cameras[1], xyz), atol=1e-6)


def pinhole_of(camera: Camera, xyz: np.ndarray) -> np.ndarray:
    h = xyz @ camera.P[:, :3].T + camera.P[:, 3]
    return h[:, :2] / h[:, 2:]
