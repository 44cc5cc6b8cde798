"""The DLT estimators against BMC's and vaila's published coefficients, degenerate input, noiseless recovery, and
Marzan & Karara's lens terms."""

from __future__ import annotations

import numpy as np
import pytest
from calibration_support import fixture_json, random_points, random_rig
from conftest import shared_file
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import dlt
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import Camera
from mocapd.daemon.stages.reconstruct.triangulate import Triangulator, triangulate

VAILA_CAMERAS = [f"c0{i}" for i in range(1, 9)]


def bmc_cube() -> tuple[np.ndarray, np.ndarray, dict]:
    data = fixture_json("bmc_dlt_cube_4views.json")
    return np.array(data["xyz"], float), np.array(data["uv"], float), data["published"]


def vaila(camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 25 control points (m), their pixel coordinates in ``camera`` and vaila's coefficients for it."""
    xyz = np.loadtxt(shared_file("vaila_dlt3d_8cam/ref3d/ref3d_realworld.csv"), delimiter=",")
    uv = np.loadtxt(
        shared_file(f"vaila_dlt3d_8cam/pixelcoords/{camera}_markers_1_line.csv"), delimiter=",", skiprows=1
    )[0, 1:].reshape(-1, 2)
    published = np.loadtxt(
        shared_file(f"vaila_dlt3d_8cam/dlt3d/{camera}_markers_1_line.dlt3d"), delimiter=",", skiprows=1
    )[1:]
    return xyz, uv, published


def test_bmc_cube_per_view_rms_and_coefficients():
    xyz, uvs, published = bmc_cube()
    for view, uv in enumerate(uvs):
        fit = dlt.calibrate(xyz, uv)  # the normalised estimator is the default
        assert abs(fit.rms_px - published["rms_residual_px_per_view"][view]) < 0.01
        assert fit.rms_px == pytest.approx(published["rms_residual_px_per_view"][view], rel=1e-8)
        # the published coefficients are printed to 9 significant digits
        np.testing.assert_allclose(fit.L, published["L_per_view_12_incl_L12eq1"][view][:11], rtol=1e-8)
        assert fit.residuals_px.shape == (8,) and fit.method == "normalized"
    assert [round(r, 3) for r in published["rms_residual_px_per_view"]] == [2.580, 3.042, 6.168, 2.792]


def test_bmc_cube_reconstruction():
    """BMC reconstructs the 8 corners from the 4 views by the homogeneous DLT with its L12 = 1 matrices, in cm."""
    xyz, uvs, published = bmc_cube()
    P = np.stack([dlt.to_matrix(dlt.calibrate(xyz, uv).L) for uv in uvs])
    points = triangulate(uvs, P, refine=False).points_mm  # the world unit of P: cm here
    np.testing.assert_allclose(points, published["reconstructed_xyz_cm"], rtol=0, atol=1e-6)
    mean_error = np.linalg.norm(points - xyz, axis=1).mean()
    assert abs(mean_error - 0.1087) < 0.001
    assert mean_error == pytest.approx(published["mean_reconstruction_error_cm"], rel=1e-7)


def test_dltx_two_camera_query_point():
    data = fixture_json("dltx_example.json")
    world = np.array(data["world_positions"], float)
    P = np.stack([dlt.to_matrix(dlt.calibrate(world, np.array(uv, float)).L) for uv in data["cameras"]])
    query = np.array(data["query_point"], float)[:, None, :]  # (2 cameras, 1 point, 2)
    point = triangulate(query, P, refine=False).points_mm[0]
    np.testing.assert_allclose(point, data["published_reconstruction"], rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("camera", VAILA_CAMERAS)
def test_vaila_coefficients_with_the_classic_estimator(camera):
    xyz, uv, published = vaila(camera)
    fit = dlt.calibrate(xyz, uv, "classic")
    # vaila writes 6 decimals: ours are within half a unit of the last (5e-7), give or take the rounding of our
    # least squares, at most m·n·κ·eps of the largest coefficient (50·11·55·2.2e-16·1.6e3 ≈ 1e-8; κ ≤ 55,
    # equilibrated).
    np.testing.assert_allclose(fit.L, published, rtol=0, atol=5e-7 + 1e-8)
    normalized = dlt.calibrate(xyz, uv)
    assert np.max(np.abs(normalized.L - published) / np.abs(published)) > 1e-3  # the two estimators differ


def test_vaila_reconstruction_of_the_control_points():
    """The 25 control points from the 8 cameras. Our classic DLT and vaila's own coefficients give the same points;
    their error (about 36 mm at 4–6 m) is the cameras' lens distortion, which the 16-parameter DLT removes. (With
    residuals of 5–12 px and the DLT's scaling in mm, the linear solution is the batched SVD fallback.)"""
    views = [vaila(c) for c in VAILA_CAMERAS]
    xyz = views[0][0] * 1000
    uvs = np.stack([uv for _, uv, _ in views])
    ours = np.stack([dlt.to_matrix(dlt.calibrate(xyz, uv, "classic").L) for _, uv, _ in views])
    theirs = np.stack(
        [dlt.to_matrix(np.r_[L[:3] / 1000, L[3], L[4:7] / 1000, L[7], L[8:] / 1000]) for _, _, L in views]
    )
    linear = triangulate(uvs, ours, refine=False)
    np.testing.assert_allclose(linear.points_mm, triangulate(uvs, theirs, refine=False).points_mm, atol=0.05)
    assert np.all(linear.n_cameras == 8)
    error_11 = np.linalg.norm(linear.points_mm - xyz, axis=1).mean()
    assert error_11 == pytest.approx(36.48, abs=0.01)
    refined = triangulate(uvs, ours)
    assert np.all(refined.rms_px <= linear.rms_px)  # the refinement minimises the reprojection error

    cameras = [
        Camera.from_dlt(c, (1920, 1080), fit.L, lens=fit.lens)
        for c, fit in zip(VAILA_CAMERAS, (dlt.calibrate_extended(xyz, uv, 16) for uv in uvs))
    ]
    extended = Triangulator.from_calibration(Calibration(tuple(cameras))).process(uvs)
    error_16 = np.linalg.norm(extended.points_mm - xyz, axis=1).mean()
    assert error_16 < 0.3 * error_11


def test_vaila_lens_terms_help_sometimes():
    """Real lenses: the 16-parameter DLT helps camera c01 (RMS 4.9 → 1.3 px); L12 alone does not help c03."""
    xyz, uv, _ = vaila("c01")
    c01 = dlt.compare_lens(xyz * 1000, uv, 16)
    assert c01.helps and c01.p_value < 1e-6 and c01.extended.rms_px < 0.3 * c01.base.rms_px
    assert "help" in c01.describe() and "do not" not in c01.describe()
    xyz, uv, _ = vaila("c03")
    c03 = dlt.compare_lens(xyz * 1000, uv, 12)
    assert not c03.helps and c03.p_value > 0.5
    assert "do not help" in c03.describe()


@pytest.mark.parametrize(
    "xyz, uv, message",
    [
        (np.zeros((5, 3)) + np.arange(5)[:, None] * [1, 2, 3], np.zeros((5, 2)), "at least 6"),
        (np.c_[np.arange(8.0), np.arange(8.0) ** 2, np.zeros(8)], np.ones((8, 2)), "coplanar"),
        (np.arange(8.0)[:, None] * [1.0, 2.0, 3.0], np.ones((8, 2)), "collinear"),
        (np.ones((8, 3)), np.ones((8, 2)), "coincide"),
        (np.eye(8, 3), np.ones((7, 2)), "lengths differ"),
        (np.eye(8, 3), np.ones((8, 3)), "(N, 2)"),
        (np.eye(8), np.ones((8, 2)), "(N, 3)"),
    ],
)
def test_degenerate_input(xyz, uv, message):
    with pytest.raises(CalibrationError, match=message.replace("(", r"\(").replace(")", r"\)")):
        dlt.calibrate(xyz, uv)


def test_nan_and_degenerate_image_points():
    xyz, uvs, _ = bmc_cube()
    uv = uvs[0].copy()
    uv[3, 1] = np.nan
    with pytest.raises(CalibrationError, match=r"control points \[3\] have NaN"):
        dlt.calibrate(xyz, uv)
    with pytest.raises(CalibrationError, match="image points all coincide"):
        dlt.calibrate(xyz, np.ones((8, 2)))
    for uv in (np.array([[0.0, 0.0], [1.0, 1.0]] * 4), np.c_[xyz[:, 0], np.full(8, 3.0)]):  # 2 places; a line
        for method in dlt.METHODS:
            with pytest.raises(CalibrationError, match="do not determine the camera"):
                dlt.calibrate(xyz, uv, method)
    with pytest.raises(CalibrationError, match="unknown DLT method"):
        dlt.calibrate(xyz, uvs[0], "svd")


def _comparable(P: np.ndarray) -> np.ndarray:
    """P scaled so that its third row's rotation part is a unit vector pointing forward."""
    return P / np.linalg.norm(P[2, :3]) * np.sign(np.linalg.det(P[:, :3]))


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(6, 40), method=st.sampled_from(dlt.METHODS))
def test_noiseless_control_points_recover_the_coefficients(seed, n, method):
    rng = np.random.default_rng(seed)
    camera = random_rig(rng, 1, skew=True)[0]
    xyz = random_points(rng, n)
    fit = dlt.calibrate(xyz, camera.project(xyz), method)
    np.testing.assert_allclose(fit.L, camera.dlt, rtol=1e-7, atol=1e-9 * np.abs(camera.dlt).max())
    expected, got = _comparable(camera.P), _comparable(dlt.to_matrix(fit.L))
    np.testing.assert_allclose(got[:, :3], expected[:, :3], atol=1e-9 * np.abs(expected[:, :3]).max())
    np.testing.assert_allclose(got[:, 3], expected[:, 3], atol=1e-9 * np.abs(expected[:, 3]).max())
    assert fit.rms_px < 1e-6
    test = random_points(rng, 20)
    np.testing.assert_allclose(dlt.project(fit.L, test), camera.project(test), atol=1e-6)


def _lens_camera(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A DLT camera with Marzan & Karara lens terms: (L, lens, control points (40, 3) mm, observed points px)."""
    camera = random_rig(rng, 1)[0]
    lens = np.array([-4e-7, 2e-13, 0.0, 3e-6, -2e-6])  # radial: −11 px at 300 px from the principal point
    xyz = random_points(rng, 40)
    uv = dlt.apply_lens(camera.project(xyz), dlt.principal_point(camera.dlt), lens)
    return camera.dlt, lens, xyz, uv


def test_extended_dlt_recovers_lens_terms():
    L, lens, xyz, uv = _lens_camera(np.random.default_rng(7))
    linear = dlt.calibrate(xyz, uv)
    extended = dlt.calibrate_extended(xyz, uv, 16)
    assert linear.rms_px > 1.0 and extended.rms_px < 1e-6
    np.testing.assert_allclose(extended.lens, lens, rtol=1e-5, atol=1e-20)
    np.testing.assert_allclose(extended.L, L, rtol=1e-6, atol=1e-9 * np.abs(L).max())
    comparison = dlt.compare_lens(xyz, uv, 14)
    assert comparison.helps and comparison.extended.n_parameters == 14
    assert comparison.extended.lens[[1, 2]].tolist() == [0.0, 0.0]  # the 14-parameter DLT has no L13, L14


def test_lens_terms_do_not_help_an_ideal_lens():
    rng = np.random.default_rng(11)
    camera = random_rig(rng, 1)[0]
    xyz = random_points(rng, 40)
    uv = camera.project(xyz) + rng.normal(0, 0.5, (40, 2))
    comparison = dlt.compare_lens(xyz, uv, 16)
    assert not comparison.helps and comparison.p_value > 0.05
    assert comparison.extended.rms_px < comparison.base.rms_px  # fewer residual degrees of freedom, not a better fit
    assert comparison.sigma_px(comparison.extended) > 0.4


def test_extended_dlt_needs_more_equations_than_parameters():
    xyz, uvs, _ = bmc_cube()
    with pytest.raises(CalibrationError, match="at least 9 control points"):
        dlt.calibrate_extended(xyz, uvs[0], 16)
    with pytest.raises(CalibrationError, match="11, 12, 14 or 16"):
        dlt.calibrate_extended(xyz, uvs[0], 13)
    assert dlt.calibrate_extended(xyz, uvs[0], 12).n_parameters == 12


def test_apply_lens_inverts_the_correction():
    rng = np.random.default_rng(3)
    lens = np.array([-4e-8, 2e-14, 1e-20, 3e-6, -2e-6])
    pp = np.array([950.0, 530.0])
    observed = rng.uniform([0, 0], [1920, 1080], (200, 2))
    ideal = observed + dlt.lens_offset(observed, pp, lens)
    np.testing.assert_allclose(dlt.apply_lens(ideal, pp, lens), observed, atol=1e-8)


def test_matrix_form():
    L = np.arange(1.0, 12.0)
    np.testing.assert_array_equal(dlt.to_matrix(L), np.append(L, 1).reshape(3, 4))
    np.testing.assert_allclose(dlt.from_matrix(-2.5 * dlt.to_matrix(L)), L)
    with pytest.raises(CalibrationError, match="principal plane"):
        dlt.from_matrix(np.c_[np.eye(3), np.zeros(3)])
    with pytest.raises(CalibrationError, match="11 coefficients"):
        dlt.to_matrix(np.ones(12))
