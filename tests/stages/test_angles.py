"""Joint angles: the Cardan X-Y-Z decomposition, its sign conventions, and Vicon Plug-in Gait as the reference."""

import ezc3d
import numpy as np
import pytest
from conftest import shared_file
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocapd.daemon.io.trials import read_trial
from mocapd.daemon.stages.model import segments
from mocapd.daemon.stages.model.angles import all_joint_angles_deg, cardan_xyz, joint_angles_deg
from mocapd.daemon.stages.model.markerset import JOINT_KIND, load_markerset
from mocapd.daemon.stages.model.rigid import Pose, unit


@settings(max_examples=60, deadline=None)
@given(a=st.floats(-170, 170), b=st.floats(-80, 80), g=st.floats(-170, 170), seed=st.integers(0, 2**32 - 1))
def test_cardan_angles_of_a_known_relative_rotation_are_recovered(a, b, g, seed):
    prox = Rotation.random(random_state=seed).as_matrix()[None]
    m = Rotation.from_euler("XYZ", [a, b, g], degrees=True).as_matrix()  # intrinsic X-Y-Z: Rx(a) Ry(b) Rz(g)
    dist = m.T @ prox  # so that prox @ distᵀ = M
    np.testing.assert_allclose(np.degrees(cardan_xyz(prox, dist))[0], [a, b, g], atol=1e-7)


def pose_of(R):
    return Pose(np.asarray(R, float)[None], np.zeros((1, 3)))


@pytest.mark.parametrize("side", ["right", "left"])
def test_sign_conventions_flexion_positive_on_both_sides(side):
    upright = pose_of(np.eye(3))
    # The distal segment turned +30° about the proximal x (to the right): its k' (pointing up, distal to proximal)
    # tilts backwards, to −y, as a thigh does when the knee swings forward. M = Rx(30°).
    flexed = pose_of(Rotation.from_euler("X", 30, degrees=True).as_matrix().T)
    assert joint_angles_deg("hip", side, upright, flexed)[0] == pytest.approx([30, 0, 0])
    assert joint_angles_deg("ankle", side, upright, flexed)[0] == pytest.approx([30, 0, 0])
    assert joint_angles_deg("knee", side, upright, flexed)[0] == pytest.approx([-30, 0, 0])
    # Adduction and internal rotation flip sign with the side, so that they are positive for the same motion
    # mirrored: about +y on the right equals about −y on the left.
    s = 1 if side == "right" else -1
    tilted = pose_of(Rotation.from_euler("Y", 10 * s, degrees=True).as_matrix().T)
    assert joint_angles_deg("hip", side, upright, tilted)[0] == pytest.approx([0, 10, 0])
    twisted = pose_of(Rotation.from_euler("Z", 15 * s, degrees=True).as_matrix().T)
    assert joint_angles_deg("knee", side, upright, twisted)[0] == pytest.approx([0, 0, 15])


def test_decomposing_the_wrong_product_gives_wrong_large_angles():
    prox = np.eye(3)[None]
    dist = Rotation.from_euler("XYZ", [70, 30, 40], degrees=True).as_matrix().T[None]
    right = np.degrees(cardan_xyz(prox, dist))[0]
    wrong = np.degrees(cardan_xyz(dist, prox))[0]
    np.testing.assert_allclose(right, [70, 30, 40], atol=1e-9)
    assert np.abs(wrong - right).max() > 20


# --- against Vicon Plug-in Gait -------------------------------------------------------------------------------


def pig_points(path):
    """All points of a PiG C3D by label, ``(F, 3)``, NaN where invalid, read independently with ezc3d."""
    c3d = ezc3d.c3d(str(path))
    labels = [s.strip() for s in c3d["parameters"]["POINT"]["LABELS"]["value"]]
    pts = np.asarray(c3d["data"]["points"][:3], float).transpose(2, 1, 0)
    pts[c3d["data"]["meta_points"]["residuals"][0].T < 0] = np.nan
    return {lab: pts[:, i] for i, lab in enumerate(labels)}


def pig_frame(p, name):
    """PiG segment axes from its O/A/L/P points: A anterior, L to the subject's left, P proximal, at segment
    lengths: x = −unit(L − O), y = unit(A − O), z = unit(P − O)."""
    o = p[name + "O"]
    return Pose(np.stack([-unit(p[name + "L"] - o), unit(p[name + "A"] - o), unit(p[name + "P"] - o)], axis=1), o)


PIG_FILES = [("pycgm_cadop_vicon_pig/Movement_trial.c3d", 0.01), ("c3dorg_samples/sample09/PlugInC3D.c3d", 0.1)]


@pytest.mark.parametrize("relative, tolerance_deg", PIG_FILES)
@pytest.mark.parametrize("side", ["right", "left"])
def test_our_cardan_angles_reproduce_plug_in_gait_from_its_own_axes(relative, tolerance_deg, side):
    p = pig_points(shared_file(relative))
    s = side[0].upper()
    pelvis, femur, tibia = pig_frame(p, "PEL"), pig_frame(p, s + "FE"), pig_frame(p, s + "TI")
    for ours, theirs in (
        (joint_angles_deg("hip", side, pelvis, femur), p[s + "HipAngles"]),
        (joint_angles_deg("knee", side, femur, tibia), p[s + "KneeAngles"]),
    ):
        ok = np.isfinite(ours).all(axis=1) & np.isfinite(theirs).all(axis=1)
        assert ok.sum() > 100
        rms = np.sqrt(np.mean((ours[ok] - theirs[ok]) ** 2, axis=0))
        assert np.all(rms <= tolerance_deg), rms


def marker_frames(path, side):
    """Our pelvis and Bell hip centre from the markers, with PiG's knee (FEO) and ankle (TIO) centres."""
    t = read_trial(path)
    m = t.marker
    psis = (m("RPSI"), m("LPSI")) if "RPSI" in t.labels else (m("SACR"), m("SACR"))
    pelvis = segments.pelvis(m("RASI"), m("LASI"), *psis)
    s = side[0].upper()
    hip = segments.hip_centre(pelvis, m("RASI"), m("LASI"), side)
    knee, ankle, kne, ank = m(s + "FEO"), m(s + "TIO"), m(s + "KNE"), m(s + "ANK")
    # A virtual medial marker mirrored through the joint centre puts the centre where PiG has it.
    thigh = segments.thigh(hip, kne, 2 * knee - kne, side)
    shank = segments.shank(kne, 2 * knee - kne, ank, 2 * ankle - ank, side)
    return pelvis, thigh, shank


@pytest.mark.parametrize("relative, _", PIG_FILES)
@pytest.mark.parametrize("side", ["right", "left"])
def test_marker_built_frames_follow_plug_in_gait_flexion(relative, _, side):
    path = shared_file(relative)
    p = pig_points(path)
    pelvis, thigh, shank = marker_frames(path, side)
    s = side[0].upper()
    for ours, theirs in (
        (joint_angles_deg("hip", side, pelvis, thigh), p[s + "HipAngles"]),
        (joint_angles_deg("knee", side, thigh, shank), p[s + "KneeAngles"]),
    ):
        ok = np.isfinite(ours).all(axis=1) & np.isfinite(theirs).all(axis=1)
        assert ok.sum() > 100
        r = np.corrcoef(ours[ok, 0], theirs[ok, 0])[0, 1]
        rms = np.sqrt(np.mean((ours[ok, 0] - theirs[ok, 0]) ** 2))
        assert r > 0.99 and rms < 5.0, (r, rms)


def test_all_joints_at_once_are_each_joint_on_its_own():
    ms = load_markerset("lower-extremity")
    rng = np.random.default_rng(4)
    poses = {
        name: Pose(Rotation.random(5, random_state=rng.integers(1 << 30)).as_matrix(), np.zeros((5, 3)))
        for name in ms.segments
    }
    poses["l_shank"].R[2] = np.nan  # unknown in frame 2
    angles = all_joint_angles_deg(ms, poses)
    assert list(angles) == list(ms.joints)
    for name, joint in ms.joints.items():
        distal = ms.segments[joint.distal]
        alone = joint_angles_deg(JOINT_KIND[distal.builder], distal.side, poses[joint.proximal], poses[joint.distal])
        np.testing.assert_array_equal(angles[name], alone)
    assert np.isnan(angles["l_knee"][2]).all() and np.isnan(angles["l_ankle"][2]).all()
    assert np.isfinite(angles["l_knee"][[0, 1, 3, 4]]).all()
