"""Correspondence: epipolar geometry, exact recovery of unlabelled points, ghost rejection, the two-camera rule,
predictions, outlier rays, two-ray points of merged spots; on random rigs and on simulated walking. The quality
targets of issue 6 (rendered frames) are the slow tests at the end."""

from __future__ import annotations

import numpy as np
import pytest
import reconstruct_support as support
from calibration_support import pinhole, random_points, random_rig

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.reconstruct import correspond
from mocapd.daemon.stages.reconstruct.correspond import Reconstructor, fundamental


def shuffled(uv: np.ndarray, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per camera, the finite centroids of ``uv`` (C, N, 2) in a random order, and which point each one is."""
    out, ids = [], []
    for c in range(len(uv)):
        seen = np.flatnonzero(np.isfinite(uv[c, :, 0]))
        order = rng.permutation(seen)
        out.append(uv[c, order])
        ids.append(order)
    return out, ids


def rig(n: int, seed: int = 0) -> Calibration:
    return Calibration(tuple(random_rig(np.random.default_rng(seed), n)))


def project(calibration: Calibration, xyz: np.ndarray) -> np.ndarray:
    """(C, N, 2) ideal projections, NaN outside the image's 4 px border (no camera reports those)."""
    uv = pinhole(calibration.P, xyz)
    size = np.array([c.resolution for c in calibration.cameras], dtype=float)[:, None, :]
    uv[~((uv >= 4) & (uv <= size - 5)).all(axis=2)] = np.nan
    return uv


def test_fundamental_matrix_is_the_epipolar_constraint():
    rng = np.random.default_rng(3)
    cal = rig(4, 3)
    xyz = random_points(rng, 30)
    uv = np.concatenate([project(cal, xyz), np.ones((4, 30, 1))], axis=2)
    a, b = np.triu_indices(4, 1)
    F = fundamental(cal.P[a], cal.P[b])
    residual = np.einsum("pni,pij,pnj->pn", uv[b], F, uv[a])
    scale = np.linalg.norm(np.einsum("pij,pnj->pni", F, uv[a])[..., :2], axis=2)
    assert np.abs(residual / scale).max() < 1e-6  # px from the epipolar line
    moved = uv[b] + np.array([0.0, 3.0, 0.0])  # 3 px down: off the line
    off = np.abs(np.einsum("pni,pij,pnj->pn", moved, F, uv[a]) / scale)
    assert off.max() <= 3.0 + 1e-6 and np.median(off) > 0.3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unlabelled_points_are_recovered_with_their_rays(seed):
    rng = np.random.default_rng(seed)
    cal = rig(8, seed)
    xyz = random_points(rng, 40)
    uv = project(cal, xyz)
    hide = rng.random(uv.shape[:2]) < 0.3
    hide[:, (np.isfinite(uv[..., 0]) & ~hide).sum(axis=0) < 3] = False  # every point stays in 3+ cameras
    uv[hide] = np.nan
    centroids, ids = shuffled(uv, rng)
    result = Reconstructor(cal).process(centroids)
    assert len(result) == 40
    who = np.argmin(np.linalg.norm(result.points_mm[:, None] - xyz[None], axis=2), axis=1)
    np.testing.assert_allclose(result.points_mm, xyz[who], atol=1e-6)
    assert sorted(who) == list(range(40))
    for c in range(8):  # each ray is that point's centroid
        has = result.rays[:, c] >= 0
        np.testing.assert_array_equal(ids[c][result.rays[has, c]], who[has])
        assert has.sum() == np.isfinite(uv[c, :, 0]).sum()
    np.testing.assert_array_equal(result.n_cameras, (result.rays >= 0).sum(axis=1))
    assert result.rms_px.max() < 1e-6 and result.ray_mm.max() < 1e-6
    assert np.all(result.predicted == -1) and result.camera_ids == cal.ids


def ghost_scene():
    """Two points A and B in one epipolar plane of cameras 0 and 1 (each centroid of one camera lies on both
    epipolar lines of the other's): pairs (A0, B1) and (B0, A1) are ghosts."""
    cal = rig(3, 7)
    c0, c1 = (c.center_mm for c in cal.cameras[:2])
    a = np.array([0.0, 0.0, 1000.0])
    b = a + 0.08 * (a - c0) + 0.05 * (c1 - c0)
    xyz = np.stack([a, b])
    uv = project(cal, xyz)
    return cal, xyz, uv


def test_two_cameras_alone_cannot_tell_points_from_ghosts_but_a_third_can():
    cal, xyz, uv = ghost_scene()
    two = [uv[0], uv[1], np.zeros((0, 2))]
    assert len(Reconstructor(cal).process(two)) == 0  # ambiguous: neither pair accepted
    three = Reconstructor(cal).process([uv[0], uv[1], uv[2]])
    assert len(three) == 2
    np.testing.assert_allclose(np.sort(three.points_mm, axis=0), np.sort(xyz, axis=0), atol=1e-6)


def test_predictions_resolve_what_two_cameras_cannot():
    cal, xyz, uv = ghost_scene()
    two = [uv[0], uv[1], np.zeros((0, 2))]
    predicted = xyz + np.array([[3.0, -2.0, 1.0], [-2.0, 2.0, 3.0]])
    result = Reconstructor(cal).process(two, predicted, np.full(2, 20.0))
    assert len(result) == 2
    np.testing.assert_array_equal(result.predicted, [0, 1])
    np.testing.assert_allclose(result.points_mm, xyz, atol=1e-6)


def test_a_two_camera_point_needs_every_camera_that_should_see_it():
    rng = np.random.default_rng(5)
    cal = rig(6, 5)
    xyz = random_points(rng, 1)
    uv = project(cal, xyz)
    alone = [uv[0], uv[1]] + [np.zeros((0, 2))] * 4  # four cameras see nothing there
    assert len(Reconstructor(cal).process(alone)) == 0
    pair = Calibration(cal.cameras[:2])  # no other camera should see it
    result = Reconstructor(pair).process([uv[0], uv[1]])
    assert len(result) == 1
    np.testing.assert_allclose(result.points_mm, xyz, atol=1e-6)


def test_a_ray_that_does_not_fit_is_dropped():
    rng = np.random.default_rng(11)
    cal = rig(8, 11)
    xyz = random_points(rng, 30)
    uv = project(cal, xyz)
    uv[3, 0] += [1.2, 0.0]  # another marker's spot, 1.2 px off point 0's image
    result = Reconstructor(cal).process(list(uv))
    who = np.argmin(np.linalg.norm(result.points_mm[:, None] - xyz[None], axis=2), axis=1)
    first = np.flatnonzero(who == 0)[0]
    assert result.rays[first, 3] == -1 and result.n_cameras[first] == 7
    np.testing.assert_allclose(result.points_mm[first], xyz[0], atol=1e-6)


def merged_scene(merged: bool):
    """Markers A and B 12 mm apart, square to cameras 0 and 1's rays (f 800-2500 px, 3.5-5 m away: their images 2-9
    px apart there), both predicted: B seen by the cameras in whose image it lies, A by cameras 0 and 1 only; with
    ``merged``, in those two A's and B's spots are one, its centroid 40 % of the way from A's image to B's (nearer
    A's: A's prediction claims it). The calibration, the true points (2, 3) mm and each camera's centroids."""
    rng = np.random.default_rng(5)
    cal = rig(6, 5)
    a = random_points(rng, 1)[0]
    across = np.cross(a - cal.cameras[0].center_mm, a - cal.cameras[1].center_mm)  # square to both their rays
    xyz = np.stack([a, a + 12.0 * across / np.linalg.norm(across)])
    uv = project(cal, xyz)
    uv[2:, 0] = np.nan  # A hidden from cameras 2-5
    if merged:
        uv[:2, 0] = 0.6 * uv[:2, 0] + 0.4 * uv[:2, 1]
        uv[:2, 1] = np.nan
    return cal, xyz, [u[np.isfinite(u[:, 0])] for u in uv]


def test_a_two_camera_point_of_spots_merged_with_another_markers_is_dropped():
    """Two cameras' merged spots place A only as far as their blend (cadop's forefoot: 10 mm off a marker hidden from
    the others, which took its label): A is not made of them, and B is found by the cameras where it is alone."""
    cal, xyz, centroids = merged_scene(merged=True)
    predicted = xyz + np.array([1.0, -1.0, 0.5])
    result = Reconstructor(cal).process(centroids, predicted, np.full(2, 20.0))
    np.testing.assert_array_equal(result.predicted, [1])
    np.testing.assert_array_equal(result.rays[0, :2], [-1, -1])
    np.testing.assert_allclose(result.points_mm[0], xyz[1], atol=1e-6)
    alone = result.n_cameras[0]
    cal, xyz, centroids = merged_scene(merged=False)  # A's own spots: a point of two rays
    result = Reconstructor(cal).process(centroids, predicted, np.full(2, 20.0))
    np.testing.assert_array_equal(result.predicted, [0, 1])
    np.testing.assert_array_equal(result.n_cameras, [2, alone + 2])
    np.testing.assert_allclose(result.points_mm, xyz, atol=1e-6)


def test_nothing_seen_and_nothing_predicted():
    cal = rig(3)
    rec = Reconstructor(cal)
    assert len(rec.process([np.zeros((0, 2))] * 3, np.full((4, 3), np.nan), np.full(4, 20.0))) == 0
    assert len(rec.process([np.array([[500.0, 400.0]]), np.zeros((0, 2)), np.zeros((0, 2))])) == 0


def test_centroid_sets_must_match_the_cameras():
    cal = rig(3)
    with pytest.raises(CalibrationError, match="3 cameras"):
        Reconstructor(cal).process([np.zeros((0, 2))] * 2)
    with pytest.raises(CalibrationError, match="two or more"):
        Reconstructor(Calibration(cal.cameras[:1]))


def test_simulated_walk_projected_frames():
    """Walking, the body's occlusion, 0.05 px noise, 8 cameras: every marker seen by 3+ cameras is found, no
    ghost, sub-millimetre points; without the tracker (every frame from scratch) and with it."""
    session = support.Session(render=False)
    pipeline = support.MarkerPipeline(session.calibration, session.markerset)
    pipeline.calibrate_static([f.centroids for f in session.static()])
    cold, warm = support.PointScore(), support.PointScore()
    for frame in session.walk(0.3):
        true = session.true_points(frame)
        cold.add(pipeline.reconstructor.process(frame.centroids), frame, true)
        warm.add(pipeline.process(frame.centroids).markers, frame, true)
    for score in (cold, warm):
        assert score.seen3 > 1000 and score.found3 == score.seen3 and score.ghosts == 0
        assert score.rms_mm < 0.3


@pytest.mark.slow
def test_quality_targets_8_cameras_rendered():
    """Issue 6, on rendered and detected frames (8 cameras, 40 markers, walking, occlusion): recall ≥ 99.9 % of
    the markers seen by 3+ cameras, ghosts ≤ 0.05 % of the points, 3-D RMS within 5 % of the true
    correspondences' maximum-likelihood triangulation."""
    points, _ = support.quality()
    assert points.seen3 > 30000
    assert points.recall3 >= 0.999
    assert points.ghost_rate <= 0.0005
    assert points.rms_mm <= 1.05 * points.optimal_rms_mm


def test_the_frames_median_residual_is_numpys():
    rng = np.random.default_rng(8)
    for n in (1, 2, 3, 8, 9, 40):
        values = rng.exponential(size=n)
        assert correspond._median(values) == float(np.median(values))


def claims(centroids_px, free, predictions_mm, gate_mm=None, radius_px=10.0):
    """``_claim.claim`` for one camera (focal 1000 px, principal point (500, 500), at the origin looking along +Z,
    1000×1000 px less a 4 px border): the centroid each prediction claims (−1: none)."""
    P = np.array([[[1000.0, 0.0, 500.0, 0.0], [0.0, 1000.0, 500.0, 0.0], [0.0, 0.0, 1.0, 0.0]]])
    uv = np.array([centroids_px], dtype=float)
    gate = None if gate_mm is None else np.array(gate_mm, dtype=float)
    out = correspond._claim.claim(
        uv,
        np.array([free]),
        np.array(predictions_mm, dtype=float),
        P,
        3.5,
        np.array([[995.5, 995.5]]),
        np.array([1000.0]),
        gate,
        radius_px,
    )
    return np.frombuffer(out, dtype=np.int64).tolist()


def test_a_prediction_claims_its_nearest_centroid_only_when_it_is_that_centroids_nearest_and_within_its_gate():
    at = lambda u, v, z=1000.0: [(u - 500.0) * z / 1000.0, (v - 500.0) * z / 1000.0, z]  # noqa: E731 (px → mm)
    # A at 500 px, B at 503: both nearest to the centroid at 501, which is A's; B claims nothing, not even the
    # centroid at 520, whose nearest prediction B is but which is not B's nearest. With the one at 501 taken, B
    # claims the one at 520 (17 px away).
    assert claims([[501, 500], [520, 500]], [True, True], [at(500, 500), at(503, 500)]) == [0, -1]
    assert claims([[501, 500], [520, 500]], [False, True], [at(500, 500), at(503, 500)], radius_px=20) == [-1, 1]
    # The gate is seen at the prediction's depth: 1 px off is within 2 mm at 1 m (2 px), not within 0.5 mm, and at
    # 4 m 2 mm is 0.5 px. A NaN gate claims nothing; without gates every claim has the radius.
    assert claims([[501, 500]], [True], [at(500, 500)], [2.0]) == [0]
    assert claims([[501, 500]], [True], [at(500, 500)], [0.5]) == [-1]
    assert claims([[501, 500]], [True], [at(500, 500, 4000.0)], [2.0]) == [-1]
    assert claims([[501, 500]], [True], [at(500, 500)], [np.nan]) == [-1]
    assert claims([[509, 500]], [True], [at(500, 500)], radius_px=10.0) == [0]
    assert claims([[511, 500]], [True], [at(500, 500)], radius_px=10.0) == [-1]
    # Equal distances: the first centroid, and the first prediction.
    assert claims([[499, 500], [501, 500]], [True, True], [at(500, 500)]) == [0]
    assert claims([[500, 500]], [True], [at(499, 500), at(501, 500)]) == [0, -1]
    # Behind the camera, or outside the image less its border, a prediction claims nothing.
    assert claims([[500, 500]], [True], [[0.0, 0.0, -1000.0]]) == [-1]
    assert claims([[2, 500]], [True], [at(2, 500)]) == [-1]
    assert claims([[4, 500]], [True], [at(4, 500)]) == [0]


def test_claims_refuse_arrays_of_the_wrong_shape_or_type():
    with pytest.raises(ValueError, match="shapes disagree"):
        correspond._claim.claim(
            np.zeros((2, 3, 2)),
            np.ones((2, 4), bool),
            np.zeros((1, 3)),
            np.zeros((2, 3, 4)),
            0.0,
            np.zeros((2, 2)),
            np.ones(2),
            None,
            1.0,
        )
    with pytest.raises(TypeError, match="uv must be a 3-D C-contiguous array of float64"):
        correspond._claim.claim(
            np.zeros((2, 3, 2), np.float32),
            np.ones((2, 3), bool),
            np.zeros((1, 3)),
            np.zeros((2, 3, 4)),
            0.0,
            np.zeros((2, 2)),
            np.ones(2),
            None,
            1.0,
        )
