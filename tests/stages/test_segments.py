"""Segment LCS builders (seed eqs 2.11–2.24 with NOTES.md): orthonormal, right-handed, mirrored sides, by hand."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mocapd.daemon.stages.model import segments
from mocapd.daemon.stages.model.angles import joint_angles_deg
from mocapd.daemon.stages.model.rigid import Pose

MIRROR = np.diag([-1.0, 1.0, 1.0])  # the sagittal plane x = 0


def right_leg(rng, frames=5):
    """Random but plausible right-side landmarks (mm, GCS) around a standing pose, per frame."""
    jitter = lambda scale: rng.normal(0, scale, size=(frames, 3))  # noqa: E731
    base = {
        "RASIS": [120, 60, 1000],
        "LASIS": [-120, 60, 1000],
        "RPSIS": [45, -110, 1040],
        "LPSIS": [-45, -110, 1040],
        "RLK": [140, 20, 520],
        "RMK": [40, 25, 515],
        "RLA": [130, -10, 90],
        "RMA": [60, 10, 95],
        "RMT1": [70, 160, 20],
        "RMT5": [130, 130, 25],
    }
    return {k: np.asarray(v, float) + jitter(25) for k, v in base.items()}


def build(m, side):
    """Pelvis and one leg from landmarks named as in Table 2.1 (R or L prefix by ``side``)."""
    x = side[0].upper()
    pel = segments.pelvis(m["RASIS"], m["LASIS"], m["RPSIS"], m["LPSIS"])
    hip = segments.hip_centre(pel, m["RASIS"], m["LASIS"], side)
    return pel, {
        "thigh": segments.thigh(hip, m[x + "LK"], m[x + "MK"], side),
        "shank": segments.shank(m[x + "LK"], m[x + "MK"], m[x + "LA"], m[x + "MA"], side),
        "foot": segments.foot(m[x + "LA"], m[x + "MA"], m[x + "MT1"], m[x + "MT5"], side),
    }


def mirrored(m):
    """The mirror image of a right side: x → −x, and the right landmarks become the left ones."""
    flip = {k: v @ MIRROR for k, v in m.items()}
    return {
        "RASIS": flip["LASIS"],
        "LASIS": flip["RASIS"],
        "RPSIS": flip["LPSIS"],
        "LPSIS": flip["RPSIS"],
        **{k.replace("R", "L", 1): v for k, v in flip.items() if not k.endswith("SIS")},
    }


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_every_built_frame_is_orthonormal_and_right_handed(seed):
    rng = np.random.default_rng(seed)
    pel, right = build(right_leg(rng), "right")
    _, left = build(mirrored(right_leg(rng)), "left")
    for pose in (pel, *right.values(), *left.values()):
        np.testing.assert_allclose(
            pose.R @ np.swapaxes(pose.R, 1, 2), np.broadcast_to(np.eye(3), pose.R.shape), atol=1e-12
        )
        np.testing.assert_allclose(np.linalg.det(pose.R), 1.0, atol=1e-12)
        np.testing.assert_allclose(np.cross(pose.R[:, 0], pose.R[:, 1]), pose.R[:, 2], atol=1e-12)  # eq 2.1


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_a_mirrored_right_side_gives_the_left_sides_mirror_image(seed):
    m = right_leg(np.random.default_rng(seed))
    pel_r, right = build(m, "right")
    pel_l, left = build(mirrored(m), "left")
    for name in right:
        # Origins mirror; the axes mirror too, but x points to the subject's right on both sides, so it flips.
        np.testing.assert_allclose(left[name].O, right[name].O @ MIRROR, atol=1e-9)
        np.testing.assert_allclose(left[name].R, MIRROR @ right[name].R @ MIRROR, atol=1e-12)
    # With the seed's sign conventions, the mirror subject has the same joint angles on its left side.
    for kind, prox, dist in (("hip", "pelvis", "thigh"), ("knee", "thigh", "shank"), ("ankle", "shank", "foot")):
        p_r = pel_r if prox == "pelvis" else right[prox]
        p_l = pel_l if prox == "pelvis" else left[prox]
        np.testing.assert_allclose(
            joint_angles_deg(kind, "left", p_l, left[dist]),
            joint_angles_deg(kind, "right", p_r, right[dist]),
            atol=1e-9,
        )


def test_pelvis_and_bell_hip_centre_by_hand():
    """Eqs 2.11–2.18 worked by hand for a pelvis tilted about X (ASIS lower than PSIS by 40 mm)."""
    one = lambda *v: np.array([v], dtype=float)  # noqa: E731
    rasis, lasis, rpsis, lpsis = one(100, 50, 1000), one(-100, 50, 1000), one(40, -100, 1040), one(-40, -100, 1040)
    pel = segments.pelvis(rasis, lasis, rpsis, lpsis)
    n = np.sqrt(150**2 + 40**2)  # |O − ½(RPSIS + LPSIS)| = |(0, 150, −40)|
    np.testing.assert_allclose(pel.O, [[0, 50, 1000]])  # eq 2.11
    np.testing.assert_allclose(
        pel.R[0],
        [
            [1, 0, 0],  # i' (eq 2.12)
            [0, 150 / n, -40 / n],  # j' = k' × i' (eq 2.15)
            [0, 40 / n, 150 / n],
        ],
    )  # k' = i' × v (eq 2.14), v = (0, 150, −40)/n
    # Bell: PW = 200 mm, P'_RHIP = (72, −38, −60) mm; P = Rᵀ P' + O = 72 i' − 38 j' − 60 k' + O.
    hip_r = segments.hip_centre(pel, rasis, lasis, "right")
    expected = [72, 50 + (-38 * 150 - 60 * 40) / n, 1000 + (38 * 40 - 60 * 150) / n]
    np.testing.assert_allclose(hip_r, [expected], atol=1e-12)
    np.testing.assert_allclose(hip_r, [[72, -2.17669, 951.81708]], atol=1e-5)
    hip_l = segments.hip_centre(pel, rasis, lasis, "left")
    np.testing.assert_allclose(hip_l, [[-72, expected[1], expected[2]]], atol=1e-12)


def test_missing_landmark_gives_nan_not_an_exception():
    m = right_leg(np.random.default_rng(1))
    m["RMK"][2] = np.nan
    m["RPSIS"][4] = np.nan
    pel, right = build(m, "right")
    assert pel.valid.tolist() == [True, True, True, True, False]
    assert right["thigh"].valid.tolist() == [True, True, False, True, False]  # needs the pelvis (hip) too
    assert right["shank"].valid.tolist() == [True, True, False, True, True]
    assert right["foot"].valid.all()
    assert isinstance(right["thigh"], Pose)


def test_standing_foot_axis_points_backwards_and_segments_point_up():
    pel, right = build(right_leg(np.random.default_rng(0), 1), "right")
    assert right["foot"].R[0, 2, 1] < -0.7  # foot k' nearly horizontal, pointing back (−Y)
    for name in ("thigh", "shank"):
        assert right[name].R[0, 2, 2] > 0.9  # k' up
        assert right[name].R[0, 0, 0] > 0.8  # i' to the right
    assert pel.R[0, 1, 1] > 0.9  # pelvis j' anterior


@pytest.mark.parametrize("side", ["right", "left"])
def test_side_sign(side):
    assert segments.side_sign(side) == (1.0 if side == "right" else -1.0)
