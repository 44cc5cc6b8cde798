"""Batched triangulation: noiseless recovery, agreement with the per-point SVD and cv2, the refinement against
scipy's least squares, residuals, unseen points, distortion, real data (caliscope); outlier rays dropped."""

from __future__ import annotations

import csv

import cv2
import numpy as np
import pytest
import scipy.optimize
from calibration_support import CENTRE_MM, FIXTURES, pinhole, random_points, random_rig
from conftest import shared_file
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.daemon.calibration import importers
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import look_at
from mocapd.daemon.stages.reconstruct import triangulate as triangulate_module
from mocapd.daemon.stages.reconstruct.triangulate import Triangulator, triangulate


def svd_loop(points2d: np.ndarray, P: np.ndarray) -> np.ndarray:
    """The common per-point way (aniposelib's triangulate_simple): stack the DLT rows, take the last singular vector."""
    out = np.full((points2d.shape[1], 3), np.nan)
    for n in range(points2d.shape[1]):
        rows = [
            r
            for c in range(len(P))
            if np.isfinite(points2d[c, n]).all()
            for r in (points2d[c, n, 0] * P[c, 2] - P[c, 0], points2d[c, n, 1] * P[c, 2] - P[c, 1])
        ]
        if len(rows) >= 4:
            x = np.linalg.svd(np.array(rows))[2][-1]
            out[n] = x[:3] / x[3]
    return out


def noisy_scene(seed: int, n_cameras: int, n_points: int, sigma_px: float, unseen: float = 0.0):
    """A random rig, random points, their ideal projections with Gaussian noise, some unseen (keeping 2 or more)."""
    rng = np.random.default_rng(seed)
    cameras = random_rig(rng, n_cameras)
    P = np.stack([c.P for c in cameras])
    xyz = random_points(rng, n_points)
    uv = pinhole(P, xyz) + rng.normal(0, sigma_px, (n_cameras, n_points, 2))
    hide = rng.random((n_cameras, n_points)) < unseen
    hide[:, hide.sum(axis=0) > n_cameras - 2] = False
    uv[hide] = np.nan
    return P, xyz, uv


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n_cameras=st.integers(2, 8),
    n_points=st.integers(1, 60),
    unseen=st.sampled_from([0.0, 0.3]),
    refine=st.booleans(),
)
def test_noiseless_projections_are_recovered(seed, n_cameras, n_points, unseen, refine):
    P, xyz, uv = noisy_scene(seed, n_cameras, n_points, 0.0, unseen)
    result = triangulate(uv, P, refine=refine)
    np.testing.assert_allclose(result.points_mm, xyz, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(result.n_cameras, np.isfinite(uv[..., 0]).sum(axis=0))
    assert np.all(result.rms_px < 1e-6) and np.all(result.ray_mm < 1e-6)


def test_fewer_than_two_cameras_is_nan():
    P, xyz, uv = noisy_scene(1, 4, 5, 0.3)
    uv[1:, 0] = np.nan  # point 0: one camera
    uv[:, 1] = np.nan  # point 1: none
    uv[2:, 2] = np.nan  # point 2: two
    for refine in (False, True):
        result = triangulate(uv, P, refine=refine)
        assert result.n_cameras.tolist() == [1, 0, 2, 4, 4]
        assert np.isnan(result.points_mm[:2]).all() and np.isnan(result.rms_px[:2]).all()
        assert np.isnan(result.ray_mm[:2]).all()
        assert np.isfinite(result.points_mm[2:]).all() and np.isfinite(result.rms_px[2:]).all()
    assert triangulate(np.zeros((4, 0, 2)), P).points_mm.shape == (0, 3)


@pytest.mark.parametrize(
    "n_cameras, unseen, noise_px, dlt_scale",
    [
        (8, 0.2, 0.5, False),
        (3, 0.0, 0.5, False),
        (2, 0.0, 0.5, False),
        (8, 0.2, 0.5, True),
        (8, 0.0, 8.0, False),
        (4, 0.2, 30.0, True),
    ],
)
def test_linear_solution_is_the_per_point_svd(n_cameras, unseen, noise_px, dlt_scale, monkeypatch):
    """Also where the Newton solution is not trusted (large residuals) and the batched SVD takes over."""
    P, _, uv = noisy_scene(2, n_cameras, 300, noise_px, unseen)
    if dlt_scale:
        P = P / P[:, 2:, 3:]
    fallbacks = []
    fallback = Triangulator._fallback

    def counted(self, points2d):
        fallbacks.append(points2d.shape[1])
        return fallback(self, points2d)

    monkeypatch.setattr(Triangulator, "_fallback", counted)
    batched = triangulate(uv, P, refine=False).points_mm
    reference = svd_loop(uv, P)
    relative = np.linalg.norm(batched - reference, axis=1) / np.linalg.norm(reference, axis=1)
    assert relative.max() < 1e-9
    assert (sum(fallbacks) > 100) == (noise_px > 1)  # at 0.3–0.5 px the Newton solution is always trusted


def test_two_view_linear_solution_is_cv2_triangulate_points():
    P, _, uv = noisy_scene(3, 2, 500, 0.5)
    X = cv2.triangulatePoints(P[0], P[1], uv[0].T.copy(), uv[1].T.copy())
    reference = (X[:3] / X[3]).T
    batched = triangulate(uv, P, refine=False).points_mm
    relative = np.linalg.norm(batched - reference, axis=1) / np.linalg.norm(reference, axis=1)
    assert relative.max() < 1e-9


def test_refinement_is_the_maximum_likelihood_estimate():
    """Under Gaussian pixel noise the refined points are scipy's per-point least squares on the reprojection error
    (its RMS 3-D error within 2 %, in fact to 1e-4 mm per point); the linear estimate's excess error is reported."""
    P, xyz, uv = noisy_scene(4, 4, 200, 1.0, unseen=0.25)
    linear = triangulate(uv, P, refine=False)
    refined = triangulate(uv, P)

    def residuals(x: np.ndarray, n: int) -> np.ndarray:
        seen = np.isfinite(uv[:, n, 0])
        return (pinhole(P[seen], x[None])[:, 0] - uv[seen, n]).ravel()

    reference = np.array(
        [
            scipy.optimize.least_squares(
                residuals, linear.points_mm[n], args=(n,), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15
            ).x
            for n in range(uv.shape[1])
        ]
    )
    rms = {
        name: np.sqrt(np.mean(np.sum((x - xyz) ** 2, axis=1)))
        for name, x in (("linear", linear.points_mm), ("refined", refined.points_mm), ("least_squares", reference))
    }
    assert abs(rms["refined"] / rms["least_squares"] - 1) < 0.02
    np.testing.assert_allclose(refined.points_mm, reference, atol=1e-4)
    assert np.all(refined.rms_px <= linear.rms_px + 1e-12)
    excess = rms["linear"] / rms["least_squares"] - 1
    print(
        f"RMS 3-D error: linear {rms['linear']:.4f} mm, refined {rms['refined']:.4f} mm, least_squares "
        f"{rms['least_squares']:.4f} mm; the linear estimate's excess {100 * excess:.2f} %"
    )
    assert excess > 0


def test_damped_steps_converge_from_a_poor_start():
    """From starts 300 mm off, the Gauss–Newton steps overshoot; the damped (LM) ones still reach the optimum."""
    P, xyz, uv = noisy_scene(5, 3, 50, 0.5)
    triangulator = Triangulator(P, max_iterations=100, tol=1e-9)
    optimum = triangulator.process(uv).points_mm
    start = optimum + np.random.default_rng(0).normal(0, 300, optimum.shape)
    X = triangulator._solve(uv, start)[0][:3]
    np.testing.assert_allclose(X.T, optimum, atol=1e-6)


def test_residuals():
    P, xyz, uv = noisy_scene(6, 5, 40, 0.8, unseen=0.3)
    result = triangulate(uv, P)
    assert_residuals_of(P, uv, result.points_mm, result.rms_px, result.ray_mm)
    assert np.all(result.ray_mm > 0.01)


def test_scale_of_the_camera_matrices_only_weights_the_linear_solution():
    P, xyz, uv = noisy_scene(7, 4, 30, 0.5)
    scaled = P * np.array([1.0, -3.0, 1e3, 1e-3])[:, None, None]
    np.testing.assert_allclose(triangulate(uv, scaled).points_mm, triangulate(uv, P).points_mm, atol=1e-4)
    np.testing.assert_allclose(triangulate(uv, scaled).ray_mm, triangulate(uv, P).ray_mm, rtol=1e-6)
    assert (
        np.abs(triangulate(uv, scaled, refine=False).points_mm - triangulate(uv, P, refine=False).points_mm).max()
        > 1e-3
    )


def test_large_inputs_equal_their_parts():
    """The points of one call are those of calls on its parts (strided views of it)."""
    P, xyz, uv = noisy_scene(8, 3, 1000, 0.0)
    triangulator = Triangulator(P)
    whole = triangulator.process(uv)
    parts = [triangulator.process(uv[:, i : i + 64]) for i in range(0, 1000, 64)]
    np.testing.assert_array_equal(np.concatenate([p.points_mm for p in parts]), whole.points_mm)
    np.testing.assert_array_equal(np.concatenate([p.n_cameras for p in parts]), whole.n_cameras)


def test_calibration_with_distortion_undistorts_first():
    rng = np.random.default_rng(9)
    calibration = Calibration(tuple(random_rig(rng, 4, dist=True)))
    xyz = random_points(rng, 100)
    observed = calibration.project(xyz)
    result = Triangulator.from_calibration(calibration).process(observed)
    np.testing.assert_allclose(result.points_mm, xyz, atol=1e-5)
    assert np.abs(triangulate(observed, calibration.P).points_mm - xyz).max() > 1.0  # without undistorting


@pytest.mark.parametrize(
    "P, points2d, message",
    [
        (np.zeros((1, 3, 4)), np.zeros((1, 1, 2)), "two or more cameras"),
        (np.full((2, 3, 4), np.nan), np.zeros((2, 1, 2)), "NaN"),
        (None, np.zeros((3, 1, 2)), r"expected \(2, N, 2\)"),
        (None, np.zeros((2, 1, 3)), r"expected \(2, N, 2\)"),
    ],
)
def test_bad_shapes(P, points2d, message):
    if P is None:
        P = noisy_scene(0, 2, 1, 0.0)[0]
    with pytest.raises(CalibrationError, match=message):
        triangulate(points2d, P)


def caliscope_observations(calibration: Calibration, path) -> np.ndarray:
    """(4, N, 2) px: caliscope's ChArUco corner detections, one column per (sync index, corner)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    keys = sorted({(int(r["sync_index"]), int(r["keypoint_id"])) for r in rows})
    index = {k: i for i, k in enumerate(keys)}
    points2d = np.full((len(calibration.cameras), len(keys), 2), np.nan)
    for r in rows:
        points2d[calibration.ids.index(r["cam_id"]), index[int(r["sync_index"]), int(r["keypoint_id"])]] = (
            float(r["img_loc_x"]),
            float(r["img_loc_y"]),
        )
    return points2d


@pytest.mark.parametrize("source", ["fixture", "shared"])
def test_caliscope_detections_triangulate_and_reproject_under_a_pixel(source):
    """Real data: caliscope's reference calibration and its ChArUco detections in 4 cameras. Every corner seen by
    two or more cameras, triangulated from all of them, reprojects with a median error under 1 px in each camera."""
    if source == "fixture":
        calibration = importers.read_camera_toml(FIXTURES / "caliscope_camera_array.toml")
        points2d = caliscope_observations(calibration, FIXTURES / "caliscope_xy_subset.csv")
    else:
        calibration = importers.read_camera_toml(shared_file("caliscope_4cam_charuco/camera_array.toml"))
        points2d = caliscope_observations(calibration, shared_file("caliscope_4cam_charuco/xy.csv"))
    result = Triangulator.from_calibration(calibration).process(points2d)
    triangulated = result.n_cameras >= 2
    assert triangulated.sum() > 0.5 * points2d.shape[1]
    error = np.linalg.norm(calibration.project(result.points_mm) - points2d, axis=-1)[:, triangulated]
    medians = np.nanmedian(error, axis=1)
    assert np.all(medians < 1.0), medians
    assert np.nanmedian(result.ray_mm) < 1.0  # mm/ray, with the cameras 1–1.5 m from the board


def per_point_gauss_newton(P: np.ndarray, uv: np.ndarray, start: np.ndarray, steps: int):
    """A reference, point by point: ``steps`` Gauss–Newton steps on the reprojection error of each point from
    ``start`` (N, 3), a step that increases the cost undone and damped (the normal matrix's diagonal times 1 + d, d
    0.1 d after a step taken, max(10 d, 1e-3) after one undone). The points (N, 3), NaN where fewer than two cameras
    see them, and whether a first step was undone (N,)."""
    X, undone = np.array(start, dtype=float), np.zeros(len(start), bool)
    for n in range(len(X)):
        seen = np.isfinite(uv[:, n]).all(axis=1)
        if seen.sum() < 2:
            X[n] = np.nan
            continue
        Ps, observed = P[seen], uv[seen, n]

        def residuals(x):
            h = Ps[:, :, :3] @ x + Ps[:, :, 3]
            return (h[:, :2] / h[:, 2:] - observed).ravel()

        damping = 0.0
        for step in range(steps):
            h = Ps[:, :, :3] @ X[n] + Ps[:, :, 3]
            J = ((Ps[:, :2, :3] - (h[:, :2] / h[:, 2:])[:, :, None] * Ps[:, 2:, :3]) / h[:, 2:, None]).reshape(-1, 3)
            r = residuals(X[n])
            A = J.T @ J
            A[np.diag_indices(3)] *= 1 + damping
            candidate = X[n] + np.linalg.solve(A, -J.T @ r)
            if np.sum(residuals(candidate) ** 2) <= r @ r:
                X[n], damping = candidate, 0.1 * damping
            else:
                damping = max(10 * damping, 1e-3)
                undone[n] |= step == 0
    return X, undone


def ray_distances(P: np.ndarray, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(C, N): the distance from each point X (N, 3) to each camera's ray through its observation uv (C, N, 2),
    from the camera centre and the ray's direction (P's left 3×3 block), without K; NaN where unseen."""
    distances = []
    for c in range(len(P)):
        centre = -np.linalg.solve(P[c, :, :3], P[c, :, 3])
        direction = np.linalg.solve(P[c, :, :3], np.column_stack([uv[c], np.ones(uv.shape[1])]).T).T
        distances.append(np.linalg.norm(np.cross(X - centre, direction), axis=1) / np.linalg.norm(direction, axis=1))
    return np.array(distances)


def assert_residuals_of(P: np.ndarray, uv: np.ndarray, X: np.ndarray, rms_px: np.ndarray, ray_mm: np.ndarray):
    """``rms_px`` and ``ray_mm`` (N,) are the RMS reprojection error and mean ray distance of the points ``X`` (N, 3)
    seen at ``uv`` (C, N, 2) px, NaN where unseen, as :func:`pinhole` and :func:`ray_distances` compute them.

    Absolute tolerances, as residuals come near zero, from the rounding of each way of computing them: a reprojection
    error is a projection (4-term dot products, a division) less the observation, a few ulps of the pixel coordinates
    each; a ray distance is a cross product with X − C (or z |e × d| / |d|), a few ulps of the point's distance to
    the camera. 16 ulps of the largest of those covers both ways."""
    error = np.linalg.norm(pinhole(P, X) - uv, axis=-1)
    eps = np.finfo(float).eps
    np.testing.assert_allclose(
        rms_px, np.sqrt(np.nanmean(error**2, axis=0)), rtol=0, atol=16 * eps * np.nanmax(np.abs(uv))
    )
    centres = np.stack([-np.linalg.solve(p[:, :3], p[:, 3]) for p in P])
    far = np.nanmax(np.linalg.norm(X - centres[:, None], axis=-1))
    np.testing.assert_allclose(ray_mm, np.nanmean(ray_distances(P, uv, X), axis=0), rtol=0, atol=16 * eps * far)


@pytest.mark.parametrize("n_cameras, skew", [(2, False), (5, True)])
def test_refinement_steps_are_those_of_a_per_point_reference(n_cameras, skew):
    """Step by step, from starts up to metres off (where some first steps overshoot and are undone), the refined
    points, their RMS residuals and ray distances are those of a per-point Gauss–Newton in numpy. With skewed K."""
    rng = np.random.default_rng(10 + n_cameras)
    P = np.stack([c.P for c in random_rig(rng, n_cameras, skew=skew)])
    xyz = random_points(rng, 3000)
    uv = pinhole(P, xyz) + rng.normal(0, 0.5, (n_cameras, 3000, 2))
    start = xyz + rng.normal(0, 2500, xyz.shape)
    depth = np.einsum("cj,nj->cn", P[:, 2, :3], start) + P[:, 2, 3:]
    near = depth.min(axis=0) > 1500  # starts 1.5 m or more in front of every camera: no step crosses one
    uv, start = uv[:, near][:, :400], start[near][:400]
    if n_cameras > 2:
        uv[rng.random(uv.shape[:2]) < 0.3] = np.nan  # 0 to 5 cameras a point; fewer than 2 is NaN
    seen = np.isfinite(uv[..., 0]).sum(axis=0)
    for steps in (1, 2, 4):  # (more, and the converged points' steps are accepted or not by the cost's rounding)
        triangulator = Triangulator(P, max_iterations=steps, tol=0.0)  # no early stop: every point takes its steps
        out, n_cameras_seen = triangulator._solve(uv, start)
        X, rms, ray = out[:3].T, out[3], out[4]
        reference, undone = per_point_gauss_newton(P, uv, start, steps)
        np.testing.assert_array_equal(n_cameras_seen, seen)
        assert np.isnan(X[seen < 2]).all() and np.isnan(rms[seen < 2]).all() and np.isnan(ray[seen < 2]).all()
        ok = seen >= 2
        # Steps of up to 9 m through 3×3 normal matrices of condition up to 1e3 (two cameras): either solver rounds
        # a step by about 1e3 · eps · 9e3 mm = 2e-9 mm.
        np.testing.assert_allclose(X, reference, rtol=0, atol=1e-8)
        assert_residuals_of(P, uv[:, ok], X[ok], rms[ok], ray[ok])  # at the points returned
        assert undone.sum() >= 10  # damped steps were taken
        if steps == 1:
            np.testing.assert_array_equal(X[undone], start[undone])


@pytest.mark.parametrize("skew", [False, True])
def test_without_steps_the_start_is_the_inhomogeneous_least_squares_solution(skew):
    """max_iterations=0: X₀, the least-squares solution of the DLT equations in X (the start of the refinement),
    with its residuals; points seen by 0 to 6 cameras."""
    rng = np.random.default_rng(12)
    P = np.stack([c.P for c in random_rig(rng, 6, skew=skew)])
    xyz = random_points(rng, 300)
    uv = pinhole(P, xyz) + rng.normal(0, 1.0, (6, 300, 2))
    k = rng.integers(0, 7, 300)
    uv[np.argsort(rng.random((6, 300)), axis=0) >= k] = np.nan
    result = Triangulator(P, max_iterations=0).process(uv)
    np.testing.assert_array_equal(result.n_cameras, k)
    assert np.isnan(result.points_mm[k < 2]).all() and np.isnan(result.ray_mm[k < 2]).all()
    reference = np.full((300, 3), np.nan)
    for n in np.flatnonzero(k >= 2):
        seen = np.isfinite(uv[:, n, 0])
        rows = (uv[seen, n, :, None] * P[seen, 2, None, :] - P[seen, :2]).reshape(-1, 4)
        reference[n] = np.linalg.lstsq(rows[:, :3], -rows[:, 3], rcond=None)[0]
    ok = k >= 2
    # Per point, relative to its distance from the origin (a coordinate can be near zero): the C code solves the
    # normal equations, lstsq by the SVD, within some κ² eps and κ eps of it; κ ≤ 5 for these rows (1e-13 is 18 κ²
    # eps).
    relative = np.linalg.norm(result.points_mm - reference, axis=1)[ok] / np.linalg.norm(reference[ok], axis=1)
    assert relative.max() < 1e-13
    assert_residuals_of(P, uv[:, ok], result.points_mm[ok], result.rms_px[ok], result.ray_mm[ok])


def test_the_points_stop_together():
    """The refinement stops after the first iteration in which no point's step exceeds ``tol``: every point has
    then taken the same number of steps, those near their optimum as many as those that started far from it."""
    P, xyz, uv = noisy_scene(13, 4, 200, 0.5, unseen=0.2)
    start = xyz + np.random.default_rng(13).normal(0, 300, xyz.shape) * (np.arange(200) % 2)[:, None]
    stepped = [Triangulator(P, max_iterations=k, tol=0.0)._solve(uv, start)[0] for k in range(1, 9)]
    taken = {}
    for tol in (1e9, 1.0, 1e-6):
        out = Triangulator(P, max_iterations=8, tol=tol)._solve(uv, start)[0]
        taken[tol] = [k for k, s in enumerate(stepped, 1) if np.array_equal(out, s, equal_nan=True)]
    assert taken[1e9] == [1]
    assert 1 < min(taken[1.0]) < min(taken[1e-6]) < 8, taken


def test_bad_types_and_arguments():
    P = noisy_scene(0, 2, 1, 0.0)[0]
    for points2d in (np.zeros((2, 1, 2), complex), np.full((2, 1, 2), "1")):
        with pytest.raises(CalibrationError, match="expected real numbers"):
            triangulate(points2d, P)
    with pytest.raises(ValueError, match="max_iterations must be a whole number >= 0"):
        Triangulator(P, max_iterations=-1)
    with pytest.raises(ValueError, match="tol must be a number >= 0"):
        Triangulator(P, tol=np.nan)


def test_the_c_solve_checks_its_buffers():
    """The C function checks what the wrapper hands it, and names the argument at fault."""
    from mocapd.daemon.stages.reconstruct import _triangulate

    triangulator = Triangulator(noisy_scene(0, 3, 1, 0.0)[0])
    cameras, uv, out, counts = triangulator._cameras, np.zeros((3, 4, 2)), np.empty((5, 4)), np.empty(4, np.int64)
    assert _triangulate.solve(uv, cameras, out, counts, False, 1, 1e-3) == 0
    bad = [
        (dict(points2d=uv.astype(np.float32)), TypeError, "points2d must be a .C, N, 2. array of float64"),
        (dict(points2d=uv[..., :1]), ValueError, r"points2d must be .*not of shape \(3, 4, 1\)"),
        (dict(cameras=cameras[:2]), ValueError, r"cameras must be .*not of shape \(2, 18\)"),
        (dict(cameras=cameras[:, ::2]), ValueError, "contiguous"),
        (dict(out=np.empty((4, 5))), ValueError, r"out must be .*\(5, N\).*not of shape \(4, 5\)"),
        (dict(out=np.empty((5, 4), np.float32)), TypeError, "out must be"),
        (dict(counts=np.empty(4)), TypeError, "counts must be .* int64"),
        (dict(counts=np.empty(3, np.int64)), ValueError, r"counts must be .*not of shape \(3\)"),
        (dict(start=np.zeros((4, 2))), ValueError, r"start must be .*not of shape \(4, 2\)"),
        (dict(start=np.zeros((4, 3)), homogeneous=True), ValueError, "homogeneous must be false"),
        (dict(max_iterations=-1), ValueError, "max_iterations must be >= 0"),
        (dict(tol=np.nan), ValueError, "tol must be a number >= 0"),
    ]
    for change, error, message in bad:
        arguments = (
            dict(points2d=uv, cameras=cameras, out=out, counts=counts, homogeneous=False, max_iterations=1, tol=1e-3)
            | change
        )
        with pytest.raises(error, match=message):
            _triangulate.solve(**arguments)
    read_only = np.empty((5, 4))
    read_only.flags.writeable = False
    with pytest.raises((BufferError, ValueError)):
        _triangulate.solve(uv, cameras, read_only, counts, False, 1, 1e-3)


def test_the_solve_lets_other_threads_run():
    """While one thread triangulates many points, another runs Python: the C solve holds no interpreter lock."""
    from test_detect_blobscan import assert_runs_without_the_lock

    P, _, uv = noisy_scene(14, 8, 100_000, 0.5)
    triangulator = Triangulator(P, max_iterations=3, tol=0.0)
    assert_runs_without_the_lock(lambda: triangulator.process(uv), 4)


def ring(n_cameras: int) -> np.ndarray:
    """P (C, 3, 4) of ``n_cameras`` evenly round the volume, 4 m from its centre and 30° up, aimed at it, f 1400 px:
    a rig like the daemon's, whose cameras weigh alike in the triangulation."""
    up = np.radians(30)
    return np.stack(
        [
            look_at(
                f"cam{i}",
                (1920, 1080),
                CENTRE_MM + 4000 * np.array([np.cos(a) * np.cos(up), np.sin(a) * np.cos(up), np.sin(up)]),
                CENTRE_MM,
                f_px=1400,
            ).P
            for i, a in enumerate(2 * np.pi * np.arange(n_cameras) / n_cameras)
        ]
    )


def planted_outliers(seed: int, n_cameras: int, n_points: int, most: int):
    """Points seen by every camera of a :func:`ring`, with 0.1 px of noise, and 0 to ``most`` of each point's rays
    (cycling) moved 5-8 px: P, the points2d (C, N, 2) and the rays moved (N, C)."""
    rng = np.random.default_rng(seed)
    P = ring(n_cameras)
    uv = pinhole(P, CENTRE_MM + rng.uniform(-600, 600, (n_points, 3))) + rng.normal(0, 0.1, (n_cameras, n_points, 2))
    planted = np.zeros((n_points, n_cameras), bool)
    for n in range(n_points):
        planted[n, rng.choice(n_cameras, n % (most + 1), replace=False)] = True
    angle = rng.uniform(0, 2 * np.pi, planted.sum())
    uv[planted.T] += rng.uniform(5, 8, len(angle))[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    return P, uv, planted


@pytest.mark.parametrize("n_cameras, most, refine", [(6, 1, True), (8, 2, True), (6, 1, False), (8, 2, False)])
def test_planted_outlier_rays_are_dropped(n_cameras, most, refine):
    """One ray 5-8 px off among 6 cameras, or one or two among 8 (0.1 px of noise): exactly those are dropped, and
    each point is then the triangulation of its good rays alone, residuals and camera count included; points
    without an outlier are left as they were. (With fewer good rays, or cameras that weigh unlike, an outlier can
    pull the first solution so far that a good ray is the worst: the rule is greedy.) The limit, 2.5 px, is above
    the RMS residual of many points with an outlier: the points looked at are those whose RMS × √n exceeds it."""
    P, uv, planted = planted_outliers(20 + n_cameras, n_cameras, 300, most)
    triangulator = Triangulator(P, refine=refine, max_iterations=2, tol=0.0)  # no early stop: per point as batched
    tri = triangulator.process(uv)
    result, dropped = triangulator.drop_outliers(uv, tri, 2.5)
    np.testing.assert_array_equal(dropped, planted)
    good = triangulator.process(np.where(planted.T[..., None], np.nan, uv))
    for field in ("points_mm", "rms_px", "ray_mm"):
        np.testing.assert_allclose(getattr(result, field), getattr(good, field), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(result.n_cameras, n_cameras - planted.sum(axis=1))
    clean = ~planted.any(axis=1)
    np.testing.assert_array_equal(result.points_mm[clean], tri.points_mm[clean])
    assert np.all(result.rms_px < 0.5) and (tri.rms_px[~clean] < 2.5).sum() > 50


def test_dropping_stops_after_c_minus_2_rays_or_below_two():
    """With a limit below the noise, every ray is an outlier while more than one is left: a point seen by all 8
    cameras keeps 2 (after C − 2 = 6 drops) and is their two-view triangulation; one seen by 3 is dropped to 1 and
    is NaN. A limit no ray exceeds drops nothing and changes nothing."""
    P, xyz, uv = noisy_scene(31, 8, 40, 0.5)
    uv[3:, 20:] = np.nan  # points 20-39: cameras 0-2 only
    triangulator = Triangulator(P, max_iterations=2, tol=0.0)
    tri = triangulator.process(uv)
    result, dropped = triangulator.drop_outliers(uv, tri, 1e-6)
    np.testing.assert_array_equal(dropped.sum(axis=1), [6] * 20 + [2] * 20)
    np.testing.assert_array_equal(result.n_cameras, [2] * 20 + [1] * 20)
    kept = triangulator.process(np.where(dropped.T[..., None], np.nan, uv))
    np.testing.assert_allclose(result.points_mm[:20], kept.points_mm[:20], rtol=1e-12, atol=0)
    np.testing.assert_allclose(result.rms_px[:20], kept.rms_px[:20], rtol=1e-12, atol=0)
    assert np.isnan(result.points_mm[20:]).all() and np.isnan(result.rms_px[20:]).all()
    assert np.isnan(result.ray_mm[20:]).all()
    same, nothing = triangulator.drop_outliers(uv, tri, 1e3)
    assert not nothing.any()
    for field in ("points_mm", "n_cameras", "rms_px", "ray_mm"):
        np.testing.assert_array_equal(getattr(same, field), getattr(tri, field))


def drop_reference(triangulator: Triangulator, P: np.ndarray, uv: np.ndarray, limit_px: float):
    """Point by point in numpy: triangulate the point, and while its ray of the largest reprojection error is over
    ``limit_px`` (at most C − 2 times), drop that ray and triangulate it again. The points (N, 3), their RMS
    residuals (N,) and the rays dropped (N, C)."""
    C, N = uv.shape[:2]
    X, rms, dropped = np.full((N, 3), np.nan), np.full(N, np.nan), np.zeros((N, C), bool)
    for n in range(N):
        part = uv[:, n : n + 1].copy()
        for drops in range(C - 1):
            tri = triangulator.process(part)
            X[n], rms[n] = tri.points_mm[0], tri.rms_px[0]
            error = np.linalg.norm(pinhole(P, X[n : n + 1]) - part, axis=-1)[:, 0]
            if drops == C - 2 or not np.isfinite(X[n]).all() or not np.nanmax(error) > limit_px:
                break
            worst = np.nanargmax(error)
            part[worst], dropped[n, worst] = np.nan, True
    return X, rms, dropped


@pytest.mark.parametrize("refine", [True, False])
def test_dropping_is_the_per_point_reference(refine, monkeypatch):
    """Rays 10-40 px off among 30 px of noise, 2-8 cameras a point: the rays dropped and the points are those of
    dropping ray by ray, point by point, in numpy. The linear solution on DLT-scaled matrices is often not trusted
    with such residuals: those points are solved by the SVD and looked at again (a second C call)."""
    rng = np.random.default_rng(32)
    P, _, uv = noisy_scene(32, 8, 400, 30.0, unseen=0.4)
    P = P / P[:, 2:, 3:]
    uv += rng.uniform(10, 40, uv.shape) * (rng.random(uv.shape[:2]) < 0.15)[..., None]
    calls = []
    drop = triangulate_module._triangulate.drop

    def counted(*args):
        calls.append(len(args))
        return drop(*args)

    monkeypatch.setattr(triangulate_module._triangulate, "drop", counted)
    triangulator = Triangulator(P, refine=refine, max_iterations=3, tol=0.0)
    result, dropped = triangulator.drop_outliers(uv, triangulator.process(uv), 50.0)
    reference, rms, reference_dropped = drop_reference(triangulator, P, uv, 50.0)
    np.testing.assert_array_equal(dropped, reference_dropped)
    np.testing.assert_array_equal(np.isnan(result.points_mm), np.isnan(reference))
    ok = np.isfinite(reference[:, 0])
    relative = np.linalg.norm(result.points_mm[ok] - reference[ok], axis=1) / np.linalg.norm(reference[ok], axis=1)
    assert relative.max() < 1e-12
    np.testing.assert_allclose(result.rms_px, rms, rtol=1e-9, atol=0)
    assert 50 < dropped.sum() < 400 and (~ok).sum() > 0
    assert (calls.count(10) > 0) == (not refine), calls  # the resumed call, with the points to look at again


def test_the_c_drop_checks_its_buffers():
    from mocapd.daemon.stages.reconstruct import _triangulate

    triangulator = Triangulator(noisy_scene(0, 3, 1, 0.0)[0])
    cameras, uv, out, counts = triangulator._cameras, np.zeros((3, 4, 2)), np.zeros((5, 4)), np.zeros(4, np.int64)
    dropped = np.zeros((4, 3), bool)
    assert _triangulate.drop(uv, cameras, out, counts, dropped, False, 1, 1e-3, 1.0) == []
    bad = [
        (dict(dropped=np.zeros((4, 3), np.uint8)), TypeError, "dropped must be .* of bool"),
        (dict(dropped=np.zeros((3, 4), bool)), ValueError, r"dropped must be .*not of shape \(3, 4\)"),
        (dict(dropped=np.zeros((4, 6), bool)[:, ::2]), ValueError, "contiguous"),
        (dict(points=np.array([0, 4])), IndexError, "points.1. is 4, not one of the 4 points"),
        (dict(points=np.array([0.0])), TypeError, "points must be None or .* int64"),
        (dict(limit=np.nan), ValueError, "limit must be a number >= 0"),
        (dict(out=np.zeros((5, 3))), ValueError, r"drop: out must be .*not of shape \(5, 3\)"),
        (dict(max_iterations=-1), ValueError, "drop: max_iterations must be >= 0"),
    ]
    for change, error, message in bad:
        arguments = (
            dict(
                points2d=uv,
                cameras=cameras,
                out=out,
                counts=counts,
                dropped=dropped,
                homogeneous=False,
                max_iterations=1,
                tol=1e-3,
                limit=1.0,
            )
            | change
        )
        with pytest.raises(error, match=message):
            _triangulate.drop(**arguments)
    with pytest.raises(ValueError, match="a triangulation of 1 points for 4 points"):
        triangulator.drop_outliers(uv, triangulator.process(uv[:, :1]), 1.0)


def test_the_drop_lets_other_threads_run():
    """The C dropping, like the solve, holds no interpreter lock."""
    from test_detect_blobscan import assert_runs_without_the_lock

    P, _, uv = noisy_scene(33, 8, 20_000, 0.5)
    triangulator = Triangulator(P, max_iterations=3, tol=0.0)
    tri = triangulator.process(uv)
    assert_runs_without_the_lock(lambda: triangulator.drop_outliers(uv, tri, 0.0), 4)
