"""GCS ↔ LCS transformations and the batched rigid fit (Söderkvist & Wedin)."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapd.daemon.stages.model import rigid

seeds = st.integers(0, 2**32 - 1)


def assume_not_collinear(points):
    """Hypothesis discards the rare draws of markers too close to a line to fix a rotation."""
    centred = points - points.mean(axis=0)
    assume(np.sqrt(np.linalg.eigvalsh(centred.T @ centred)[:2].sum() / len(points)) > 10 * rigid.COLLINEAR_MM)


def random_cloud(rng, n):
    """N random markers in a 300 mm box, not (nearly) collinear."""
    cloud = rng.uniform(-150, 150, size=(n, 3))
    assume_not_collinear(cloud)
    return cloud


@settings(max_examples=60, deadline=None)
@given(seed=seeds, n=st.integers(3, 12), frames=st.integers(1, 6))
def test_random_rigid_motion_is_recovered(seed, n, frames):
    rng = np.random.default_rng(seed)
    cloud = random_cloud(rng, n)
    R = Rotation.random(frames, random_state=seed).as_matrix()  # GCS → LCS
    O = rng.uniform(-2000, 2000, size=(frames, 3))
    measured = cloud @ R + O[:, None, :]  # Rᵀ p' + O, per frame
    pose, residual = rigid.fit(cloud, measured)
    np.testing.assert_allclose(pose.R, R, atol=1e-9)
    np.testing.assert_allclose(pose.O, O, atol=1e-9)
    assert np.all(residual < 1e-9)
    np.testing.assert_allclose(np.linalg.det(pose.R), 1.0, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_fit_with_missing_markers_uses_the_visible_ones(seed):
    rng = np.random.default_rng(seed)
    cloud = random_cloud(rng, 5)
    assume_not_collinear(cloud[2:])  # the three that frame 1 sees
    R = Rotation.random(5, random_state=seed).as_matrix()
    O = rng.uniform(-500, 500, size=(5, 3))
    measured = cloud @ R + O[:, None, :]
    measured[0, 1] = np.nan  # 4 of 5 seen
    measured[1, :2] = np.nan  # 3 of 5 seen
    measured[2, :3] = np.nan  # 2 of 5: untracked
    measured[4] = np.nan  # none seen: untracked, not an error
    pose, residual = rigid.fit(cloud, measured)
    np.testing.assert_allclose(pose.R[[0, 1, 3]], R[[0, 1, 3]], atol=1e-9)
    assert np.isnan(pose.R[2]).all() and np.isnan(pose.O[2]).all() and np.isnan(residual[2])
    assert pose.valid.tolist() == [True, True, False, True, False] and np.isnan(residual[4])


def test_fit_refuses_collinear_markers_and_honours_min_markers():
    line = np.array([[0.0, 0, 0], [50, 0, 0], [100, 0, 0.5]])
    pose, residual = rigid.fit(line, line[None])
    assert not pose.valid[0] and np.isnan(residual[0])
    cloud = np.array([[0.0, 0, 0], [50, 0, 0], [0, 60, 0], [10, 10, 40]])
    measured = np.stack([cloud, cloud])
    measured[1, 3] = np.nan
    pose, _ = rigid.fit(cloud, measured, min_markers=4)
    assert pose.valid.tolist() == [True, False]


def test_residual_is_the_rms_distance_in_mm():
    cloud = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]])
    measured = cloud.copy()[None]
    measured[0, :, 2] += np.array([1.0, -1.0, 1.0, -1.0]) * 2.0  # ±2 mm, mean-free along z: not absorbed by O
    pose, residual = rigid.fit(cloud, measured)
    assert 0 < residual[0] <= 2.0
    expected = np.sqrt(np.mean(np.sum((pose.to_gcs(cloud[None]) - measured) ** 2, axis=2)))
    assert residual[0] == pytest.approx(expected, rel=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=seeds)
def test_to_lcs_inverts_to_gcs_and_quaternion_is_of_r_transpose(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.random(3, random_state=seed).as_matrix()
    pose = rigid.Pose(R, rng.uniform(-1000, 1000, size=(3, 3)))
    p = rng.uniform(-500, 500, size=(3, 7, 3))
    np.testing.assert_allclose(pose.to_gcs(pose.to_lcs(p)), p, atol=1e-9)
    np.testing.assert_allclose(pose.to_lcs(pose.to_gcs(p[:, 0])), p[:, 0], atol=1e-9)
    q = pose.quaternion_wxyz()
    assert np.all(q[:, 0] >= 0)
    back = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(back, np.swapaxes(R, 1, 2), atol=1e-12)


def test_eq_2_10_by_hand():
    # A segment turned 90° about Z: its i' is the GCS Y axis, j' is −X, k' is Z.
    R = np.array([[[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]])
    pose = rigid.Pose(R, np.array([[10.0, 20, 30]]))
    np.testing.assert_allclose(pose.to_gcs([1.0, 0, 0]), [[10, 21, 30]])  # 1 mm along i' is +Y
    np.testing.assert_allclose(pose.to_lcs(np.array([[10.0, 20, 35]])), [[0, 0, 5]])
    assert np.isnan(rigid.Pose(np.full((1, 3, 3), np.nan), np.full((1, 3), np.nan)).quaternion_wxyz()).all()


def test_quaternion_takes_each_of_shepperds_four_pivots_as_scipy_does():
    # Half turns about x, y and z make x, y or z the largest component (the pivot), a small turn w; near a half
    # turn the pivot's neighbours are tiny, where a pivot chosen badly would lose digits.
    turns = [
        [0.1, 0.2, -0.3],
        [np.pi, 0, 0],
        [0, np.pi, 0],
        [0, 0, np.pi],
        [np.pi - 1e-6, 1e-7, 0],
        [0, -np.pi + 1e-9, 1e-9],
        [1, 1, 1],
        [-2, 1.5, 0.5],
    ]
    to_gcs = Rotation.from_rotvec(turns).as_matrix()  # Rᵀ, LCS → GCS
    pose = rigid.Pose(np.swapaxes(to_gcs, 1, 2), np.zeros((len(turns), 3)))
    q = pose.quaternion_wxyz()
    expected = Rotation.from_matrix(to_gcs).as_quat(scalar_first=True)
    expected *= np.where(expected[:, :1] < 0, -1.0, 1.0)
    np.testing.assert_allclose(q, expected, rtol=0, atol=2e-16 * 4)
    assert {int(np.argmax(np.abs(row))) for row in q} == {0, 1, 2, 3}  # every pivot was taken


def test_quaternion_is_nan_where_the_pose_is_unknown():
    R = np.stack([np.eye(3)] * 3)
    R[1, 2, 0] = np.nan
    O = np.zeros((3, 3))
    O[2, 1] = np.nan
    q = rigid.Pose(R, O).quaternion_wxyz()
    assert q[0].tolist() == [1.0, 0.0, 0.0, 0.0] and np.isnan(q[1:]).all()


def assert_no_nearby_rotation_fits_better(rng, cloud, measured, pose, residual):
    np.testing.assert_allclose(np.linalg.det(pose.R), 1.0, atol=1e-12)

    def rms(R: np.ndarray) -> float:
        placed = cloud @ R
        return float(np.sqrt(np.mean(np.sum((placed + (measured - placed).mean(axis=0) - measured) ** 2, axis=1))))

    assert residual[0] == pytest.approx(rms(pose.R[0]), rel=1e-9)
    for turn in Rotation.random(20, random_state=rng).as_rotvec() * 1e-3:
        assert rms(pose.R[0] @ Rotation.from_rotvec(turn).as_matrix()) >= residual[0] * (1 - 1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(4, 8))
def test_a_mirrored_cloud_gets_the_best_proper_rotation(seed, n):
    # The unconstrained best orthogonal fit of a mirror image is a reflection; the fit must take the best rotation.
    rng = np.random.default_rng(seed)
    cloud = random_cloud(rng, n)
    measured = (cloud * [1.0, 1.0, -1.0]) @ Rotation.random(random_state=seed).as_matrix() + [100.0, -50, 900]
    pose, residual = rigid.fit(cloud, measured[None])
    assert_no_nearby_rotation_fits_better(rng, cloud, measured, pose, residual)


@settings(max_examples=30, deadline=None)
@given(seed=seeds, n=st.integers(3, 6))
def test_a_noisy_cloud_gets_the_least_squares_rotation(seed, n):
    # Three markers (always in a plane) are the tracker's usual case.
    rng = np.random.default_rng(seed)
    cloud = random_cloud(rng, n)
    measured = cloud @ Rotation.random(random_state=seed).as_matrix() + rng.normal(0, 2.0, (n, 3)) + [10.0, 20, 30]
    pose, residual = rigid.fit(cloud, measured[None])
    assert_no_nearby_rotation_fits_better(rng, cloud, measured, pose, residual)


def kabsch(reference, measured):
    """The independent check of :func:`rigid.fit`: the SVD solution (Kabsch; Söderkvist & Wedin) with its sign mended
    to a proper rotation, batched with ``np.linalg.svd``. ``reference`` (N, 3), ``measured`` (F, N, 3) NaN where
    unseen → R (F, 3, 3) GCS → LCS, O (F, 3) and the RMS residual (F,) over the seen markers."""
    seen = np.isfinite(measured).all(axis=2)
    w = seen / np.maximum(seen.sum(axis=1, keepdims=True), 1)  # (F, N) weights summing to 1
    p = np.where(seen[..., None], measured, 0.0)
    c_ref, c_meas = w @ reference, np.einsum("fn,fni->fi", w, p)
    q = reference[None] - c_ref[:, None]
    d = np.where(seen[..., None], p - c_meas[:, None], 0.0)
    U, _, Vt = np.linalg.svd(np.einsum("fn,fni,fnj->fij", w, q, d))  # Σ q dᵀ = U S Vᵀ; d ≈ Q q, Q = V Uᵀ
    D = np.ones((len(U), 3))
    D[:, 2] = np.sign(np.linalg.det(np.swapaxes(Vt, 1, 2) @ np.swapaxes(U, 1, 2)))
    R = (U * D[:, None, :]) @ Vt  # R = Qᵀ = U D Vᵀ
    O = c_meas - np.einsum("fi,fij->fj", c_ref, R)
    error = np.einsum("ni,fij->fnj", reference, R) + O[:, None] - p
    residual = np.sqrt(np.einsum("fn,fni,fni->f", w, error, error))
    return R, O, residual


def assert_fits_like_kabsch(cloud, measured, fitted):
    pose, residual = rigid.fit(cloud, measured)
    assert pose.valid.tolist() == fitted.tolist() and (np.isfinite(residual) == fitted).all()
    R, O, expected = kabsch(cloud, measured[fitted])
    np.testing.assert_allclose(pose.R[fitted], R, rtol=0, atol=1e-9)
    np.testing.assert_allclose(pose.O[fitted], O, rtol=0, atol=1e-9)
    np.testing.assert_allclose(residual[fitted], expected, rtol=1e-9, atol=1e-9)
    assert np.isnan(pose.R[~fitted]).all() and np.isnan(pose.O[~fitted]).all()


def test_a_large_batch_matches_kabsch_with_noise_gaps_and_half_turns():
    # 10 000 frames of 6 markers 1.5 m from the origin, 1 mm of noise, a third of them unseen at random (some frames
    # see 0 to 2: no fit), a tenth of the frames half turns (the quaternion's w is 0) and a tenth mirrored (the SVD's
    # best orthogonal fit is then a reflection, which Kabsch's sign mends). Far from the origin, O is within 1e-9 mm
    # only if the moments are taken about the centroids.
    rng = np.random.default_rng(7)
    F, n = 10_000, 6
    cloud = rng.uniform(-150, 150, size=(n, 3)) + [400.0, -900, 1200]
    turns = Rotation.random(F, random_state=7).as_rotvec()
    axes = turns[: F // 10] / np.linalg.norm(turns[: F // 10], axis=1)[:, None]
    turns[: F // 10] = axes * np.pi
    R = Rotation.from_rotvec(turns).as_matrix()
    mirror = np.ones((F, 1, 3))
    mirror[F // 10 : F // 5, :, 2] = -1.0
    measured = (cloud * mirror) @ R + rng.uniform(-2000, 2000, size=(F, 1, 3)) + rng.normal(0, 1.0, (F, n, 3))
    measured[rng.random((F, n)) < 0.35] = np.nan
    measured[::97, 0, 2] = np.nan  # one coordinate lost: unseen too
    seen = np.isfinite(measured).all(axis=2).sum(axis=1)
    assert {0, 1, 2} <= set(seen.tolist())
    assert_fits_like_kabsch(cloud, measured, seen >= 3)
    exact = cloud @ R[: F // 10] + 5.0  # the half turns, without noise
    pose, residual = rigid.fit(cloud, exact)
    np.testing.assert_allclose(pose.R, R[: F // 10], rtol=0, atol=1e-12)
    assert np.all(residual < 1e-9)


def test_min_markers_below_three_still_needs_three():
    cloud = np.array([[0.0, 0, 0], [80, 0, 0], [0, 90, 0], [10, 20, 70]])
    measured = np.repeat(cloud[None], 4, axis=0)
    for f in range(3):
        measured[f, f + 1 :] = np.nan  # 1, 2 and 3 markers seen
    measured[3] = np.nan
    pose, residual = rigid.fit(cloud, measured, min_markers=1)
    assert pose.valid.tolist() == [False, False, True, False]
    assert np.isnan(residual).tolist() == [True, True, False, True]


@pytest.mark.parametrize("side", [-1, 1])
def test_the_collinear_threshold_on_both_sides(side):
    # Four markers along x whose RMS distance from their best-fit line (the x axis: Σ x y = 0) is exactly a.
    a = rigid.COLLINEAR_MM * (1 + side * 1e-6)
    line = np.array([[-90.0, a, 0], [-30, -a, 0], [30, -a, 0], [90, a, 0]]) + [300.0, -40, 25]
    R = Rotation.random(20, random_state=5).as_matrix()
    measured = line @ R + [[[10.0, 20, 30]]]
    assert_fits_like_kabsch(line, measured, np.full(20, side > 0))


def test_fit_names_bad_shapes_and_a_reference_that_is_not_finite():
    cloud = np.zeros((4, 3))
    with pytest.raises(ValueError, match=r"measured \(F, N, 3\).*\(4, 3\) and \(4, 3\)"):
        rigid.fit(cloud, cloud)  # one frame without its axis
    with pytest.raises(ValueError, match=r"\(4, 3\) and \(2, 5, 3\)"):
        rigid.fit(cloud, np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        rigid.fit(cloud[:, :2], np.zeros((2, 4, 2)))
    bad = cloud.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="reference marker 2 is not finite"):
        rigid.fit(bad, np.zeros((1, 4, 3)))
    pose, residual = rigid.fit(cloud, np.zeros((0, 4, 3)))
    assert pose.R.shape == (0, 3, 3) and pose.O.shape == (0, 3) and residual.shape == (0,)
