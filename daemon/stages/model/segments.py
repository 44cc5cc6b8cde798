"""Segment LCS from anatomical landmarks: pelvis, thigh, shank and foot (seed eqs 2.11–2.24, completed as in
``shared/seeds/NOTES.md``).

Every builder takes landmark trajectories ``(F, 3)`` mm in the GCS and returns a :class:`~.rigid.Pose` over the F
frames. A frame with a missing (NaN) landmark gives a NaN pose, never an exception. The LCS is x lateral (to the
subject's right on both sides), y anterior, z axial, right-handed.

Choices the chapter leaves open, made as most gait software makes them:
- every cross product of non-orthogonal vectors is normalised (the chapter's eq 2.14 is not);
- eq 2.22 repeats 2.21; the lateral axis is ``i = j × k``;
- the shank is "proximal biased" (origin at the knee), and the foot follows the same recipe, with k from the
  midpoint of the metatarsal heads to the ankle centre: a standing foot's k is nearly horizontal, pointing back;
- on the left side the helper vector points from lateral to medial (``v = unit(medial − lateral)``), so x points to
  the subject's right; the left hip centre has ``x = −0.36 PW``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from .rigid import Pose, unit

Side = Literal["right", "left"]

BELL_HIP_CENTRE = np.array([0.36, -0.19, -0.30])
"""Hip joint centre in the pelvis LCS, in units of the inter-ASIS distance (Bell et al. 1989; seed eq 2.17), right
side. The left side mirrors x."""

ROLES = {
    "pelvis": ("right_asis", "left_asis", "right_psis", "left_psis"),
    "thigh": ("lateral_epicondyle", "medial_epicondyle"),
    "shank": ("lateral_epicondyle", "medial_epicondyle", "lateral_malleolus", "medial_malleolus"),
    "foot": ("lateral_malleolus", "medial_malleolus", "first_metatarsal", "fifth_metatarsal"),
}
"""The landmarks each builder needs, by role. A marker set maps each role to one of its markers."""


def side_sign(side: Side) -> float:
    """+1 on the right, −1 on the left."""
    return 1.0 if side == "right" else -1.0


def _pose(i: np.ndarray, j: np.ndarray, k: np.ndarray, origin: np.ndarray) -> Pose:
    rot = np.stack([i, j, k], axis=1)  # rows are i', j', k' (eq 2.8 / 2.16)
    bad = ~np.isfinite(rot).all(axis=(1, 2)) | ~np.isfinite(origin).all(axis=1)
    rot[bad] = np.nan
    origin = np.where(bad[:, None], np.nan, origin)
    return Pose(rot, origin)


def pelvis(right_asis: np.ndarray, left_asis: np.ndarray, right_psis: np.ndarray, left_psis: np.ndarray) -> Pose:
    """Pelvis LCS (eqs 2.11–2.16): origin midway between the ASIS, i towards the right ASIS, k normal to the plane
    of i and the PSIS-midpoint-to-origin vector, j = k × i. Inputs ``(F, 3)`` mm."""
    origin = 0.5 * (right_asis + left_asis)  # eq 2.11
    i = unit(right_asis - origin)  # eq 2.12
    v = unit(origin - 0.5 * (right_psis + left_psis))  # eq 2.13
    k = unit(np.cross(i, v))  # eq 2.14, normalised
    j = np.cross(k, i)  # eq 2.15
    return _pose(i, j, k, origin)


def hip_centre(pelvis_pose: Pose, right_asis: np.ndarray, left_asis: np.ndarray, side: Side) -> np.ndarray:
    """Bell's hip joint centre in the GCS (eqs 2.17–2.18): ``(F, 3)`` mm."""
    width = np.linalg.norm(right_asis - left_asis, axis=-1)  # PW = |RASIS − LASIS|
    local = width[:, None] * BELL_HIP_CENTRE * np.array([side_sign(side), 1.0, 1.0])
    return pelvis_pose.to_gcs(local)  # P = Rᵀ P' + O


def _axial(
    origin: np.ndarray, proximal: np.ndarray, distal: np.ndarray, lateral: np.ndarray, medial: np.ndarray, side: Side
) -> Pose:
    """The recipe shared by thigh, shank and foot (NOTES.md): k from the distal to the proximal point, v from the
    medial to the lateral landmark on the right (lateral to medial on the left), j = unit(k × v), i = j × k."""
    k = unit(proximal - distal)
    v = side_sign(side) * unit(lateral - medial)
    j = unit(np.cross(k, v))
    i = np.cross(j, k)
    return _pose(i, j, k, origin)


def thigh(hip: np.ndarray, lateral_epicondyle: np.ndarray, medial_epicondyle: np.ndarray, side: Side) -> Pose:
    """Thigh LCS (eqs 2.18–2.23): origin at the hip centre, k from the epicondyle midpoint to the hip."""
    knee = 0.5 * (lateral_epicondyle + medial_epicondyle)
    return _axial(hip, hip, knee, lateral_epicondyle, medial_epicondyle, side)


def shank(
    lateral_epicondyle: np.ndarray,
    medial_epicondyle: np.ndarray,
    lateral_malleolus: np.ndarray,
    medial_malleolus: np.ndarray,
    side: Side,
) -> Pose:
    """Proximal-biased shank LCS (eq 2.24 ff.): origin at the epicondyle midpoint, k from the malleolus midpoint,
    v along the epicondyles."""
    knee = 0.5 * (lateral_epicondyle + medial_epicondyle)
    ankle = 0.5 * (lateral_malleolus + medial_malleolus)
    return _axial(knee, knee, ankle, lateral_epicondyle, medial_epicondyle, side)


def foot(
    lateral_malleolus: np.ndarray,
    medial_malleolus: np.ndarray,
    first_metatarsal: np.ndarray,
    fifth_metatarsal: np.ndarray,
    side: Side,
) -> Pose:
    """Foot LCS (NOTES.md): origin at the ankle centre, k from the metatarsal-head midpoint to the ankle, v from the
    first to the fifth metatarsal head (on the right)."""
    ankle = 0.5 * (lateral_malleolus + medial_malleolus)
    toes = 0.5 * (first_metatarsal + fifth_metatarsal)
    return _axial(ankle, ankle, toes, fifth_metatarsal, first_metatarsal, side)
