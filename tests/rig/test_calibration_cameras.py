"""The camera model: DLT ↔ P ↔ K, R, t ↔ OpenCV, projection and undistortion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from calibration_support import CENTRE_MM, random_points, random_rig
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import dlt
from mocapd.daemon.rig.cameras import Camera, compose, decompose, look_at

seeds = st.integers(0, 2**32 - 1)


def assert_same_camera(a: Camera, b: Camera, rtol: float = 1e-9) -> None:
    np.testing.assert_allclose(b.K, a.K, rtol=rtol, atol=rtol * a.K[0, 0])
    np.testing.assert_allclose(b.R, a.R, atol=rtol)
    np.testing.assert_allclose(b.t_mm, a.t_mm, atol=rtol * np.abs(a.t_mm).max())


@settings(max_examples=50, deadline=None)
@given(seed=seeds, scale=st.floats(-1e3, 1e3).filter(lambda s: abs(s) > 1e-3))
def test_decompose_inverts_compose_at_any_scale(seed, scale):
    camera = random_rig(np.random.default_rng(seed), 3, skew=True)[seed % 3]
    K, R, t = decompose(scale * camera.P)
    assert K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] == 1
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert_same_camera(camera, Camera("x", camera.resolution, K, R, t))
    np.testing.assert_allclose(compose(K, R, t), camera.P, rtol=1e-9, atol=1e-9 * np.abs(camera.P).max())


@settings(max_examples=50, deadline=None)
@given(seed=seeds)
def test_dlt_round_trip(seed):
    camera = random_rig(np.random.default_rng(seed), 1, skew=True)[0]
    back = Camera.from_dlt(camera.id, camera.resolution, camera.dlt)
    assert_same_camera(camera, back)
    np.testing.assert_allclose(back.dlt, camera.dlt, rtol=1e-9, atol=1e-12 * np.abs(camera.dlt).max())
    xyz = random_points(np.random.default_rng(seed), 10)
    np.testing.assert_allclose(dlt.project(camera.dlt, xyz), camera.project(xyz), atol=1e-7)
    np.testing.assert_allclose(
        camera.depth_mm(xyz), np.linalg.norm((xyz - camera.center_mm) @ camera.R.T * [0, 0, 1], axis=1)
    )


@settings(max_examples=50, deadline=None)
@given(seed=seeds)
def test_opencv_round_trip_and_projection(seed):
    rng = np.random.default_rng(seed)
    camera = random_rig(rng, 1, dist=True)[0]
    K, dist, rvec, tvec = camera.opencv()
    assert rvec.shape == (3,) and tvec.shape == (3,)
    back = Camera.from_opencv(camera.id, camera.resolution, K, dist, rvec, tvec)
    assert_same_camera(camera, back)
    np.testing.assert_array_equal(back.dist, camera.dist)
    xyz = random_points(rng, 30)
    expected = cv2.projectPoints(xyz, rvec, tvec, K, dist)[0].reshape(-1, 2)  # no skew here: cv2 applies K fully
    np.testing.assert_allclose(camera.project(xyz), expected, atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(seed=seeds, skew=st.booleans())
def test_undistort_inverts_projection(seed, skew):
    rng = np.random.default_rng(seed)
    camera = random_rig(rng, 1, skew=skew, dist=True)[0]
    xyz = random_points(rng, 50)
    ideal = Camera(camera.id, camera.resolution, camera.K, camera.R, camera.t_mm).project(xyz)
    h = xyz @ camera.P[:, :3].T + camera.P[:, 3]
    np.testing.assert_allclose(ideal, h[:, :2] / h[:, 2:], atol=1e-8)  # the skew is honoured
    observed = camera.project(xyz)
    assert np.abs(observed - ideal).max() > 0.01  # the distortion does something
    np.testing.assert_allclose(camera.undistort(observed), ideal, atol=1e-6)


def test_undistort_keeps_nan_and_a_camera_without_distortion_is_identity():
    camera = random_rig(np.random.default_rng(1), 1, dist=True)[0]
    uv = np.array([[100.0, 200.0], [np.nan, np.nan], [900.0, 500.0]])
    out = camera.undistort(uv)
    assert np.isnan(out[1]).all() and np.isfinite(out[[0, 2]]).all()
    assert np.isnan(camera.undistort(np.full((2, 2), np.nan))).all()
    plain = Camera("p", (640, 480), camera.K, camera.R, camera.t_mm)
    assert not plain.distorted and camera.distorted
    np.testing.assert_array_equal(plain.undistort(uv), uv)


def test_dlt_lens_terms_projection_round_trip():
    camera = random_rig(np.random.default_rng(5), 1)[0]
    lens = np.array([-4e-7, 2e-13, 0.0, 3e-6, -2e-6])
    with_lens = Camera.from_dlt("m", camera.resolution, camera.dlt, lens=lens)
    xyz = random_points(np.random.default_rng(6), 40)
    observed = with_lens.project(xyz)
    assert np.abs(observed - camera.project(xyz)).max() > 1.0
    np.testing.assert_allclose(with_lens.undistort(observed), camera.project(xyz), atol=1e-6)
    with pytest.raises(CalibrationError, match="OpenCV cannot"):
        with_lens.opencv()


def test_points_behind_the_camera_do_not_project():
    camera = look_at("c", (1280, 1024), [0.0, -4000.0, 1000.0], CENTRE_MM, f_px=1200)
    uv = camera.project(np.array([[0.0, 0.0, 1000.0], [0.0, -5000.0, 1000.0], [0.0, -4000.0, 1000.0]]))
    np.testing.assert_allclose(uv[0], [639.5, 511.5])
    assert np.isnan(uv[1:]).all()


def test_look_at():
    camera = look_at("c", (1280, 1024), [3000.0, 0.0, 2000.0], [0.0, 0.0, 1000.0], f_px=1000)
    np.testing.assert_allclose(camera.center_mm, [3000.0, 0.0, 2000.0])
    above, right = camera.project(np.array([[0.0, 0.0, 1500.0], [0.0, 500.0, 1000.0]]))
    assert above[1] < 511.5  # up in the world is up in the image (v down)
    assert right[0] > 639.5  # looking along −X with Z up, forward × up = +Y is on the image's right
    with pytest.raises(CalibrationError, match="parallel"):
        look_at("c", (10, 10), [0.0, 0.0, 5000.0], [0.0, 0.0, 0.0], f_px=100)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(R=np.diag([1.0, 1.0, -1.0])), "reflection"),
        (dict(R=np.eye(3) * 1.01), "not a rotation"),
        (dict(K=np.array([[1000.0, 0, 500], [0, -1000.0, 500], [0, 0, 1]])), "fx, fy > 0"),
        (dict(K=np.array([[1000.0, 0, 500], [1.0, 1000.0, 500], [0, 0, 1]])), "expected"),
        (dict(t_mm=np.array([0.0, np.nan, 0.0])), "t_mm"),
        (dict(dist=np.zeros(3)), "4, 5, 8, 12 or 14"),
        (dict(dist=np.array([0.1, 0, 0, 0]), lens=np.ones(5)), "two lens models"),
        (dict(lens=np.ones(4)), "L12..L16"),
        (dict(resolution=(0, 480)), "resolution"),
    ],
)
def test_invalid_cameras(change, message):
    values = dict(
        camera_id="c",
        resolution=(640, 480),
        K=np.array([[1000.0, 0, 320], [0, 1000.0, 240], [0, 0, 1]]),
        R=np.eye(3),
        t_mm=np.array([0.0, 0.0, 3000.0]),
    )
    values.update(change)
    with pytest.raises(CalibrationError, match=message):
        Camera(values.pop("camera_id"), **values)


def test_singular_matrix_is_not_a_camera():
    with pytest.raises(CalibrationError, match="singular"):
        decompose(np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [1.0, 1.0, 0, 1]]))
    with pytest.raises(CalibrationError, match="singular"):
        Camera.from_dlt("c", (10, 10), np.zeros(11))
