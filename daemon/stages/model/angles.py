"""Joint angles: Cardan X-Y-Z angles of the distal segment relative to the proximal one (Grood & Suntay's joint
coordinate system; conventions in ``docs/kinematics.md``).

``M = R_prox @ R_distᵀ`` holds the distal axes in proximal coordinates. It is decomposed as
``M = Rx(a) Ry(b) Rz(g)``: flexion about the proximal x, ab/adduction about the floating y, axial rotation about the
distal z. Decomposing ``R_dist @ R_proxᵀ`` instead gives wrong angles (NOTES.md). With ``s = +1`` on the right and
``−1`` on the left, the published angles are

- hip   = (a, s·b, s·g): flexion, adduction, internal rotation positive;
- knee  = (−a, s·b, s·g): knee bend (flexion) positive;
- ankle = (a, s·b, s·g): dorsiflexion positive; the third angle is positive when the dorsum turns medially.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from .markerset import JOINT_KIND, MarkerSet
from .rigid import Pose
from .segments import side_sign

COMPONENTS = ("flexion", "adduction", "rotation")
"""The names of the three angles of every joint, in order."""


def cardan_xyz(proximal: np.ndarray, distal: np.ndarray) -> np.ndarray:
    """Raw Cardan angles ``(F, 3)`` radians ``(a, b, g)`` of ``M = proximal @ distalᵀ = Rx(a) Ry(b) Rz(g)``, from
    the two ``(F, 3, 3)`` GCS → LCS matrices."""
    m = proximal @ np.swapaxes(distal, 1, 2)
    out = np.empty((len(m), 3))
    np.arctan2(-m[:, 1, 2], m[:, 2, 2], out=out[:, 0])
    np.arcsin(np.minimum(np.maximum(m[:, 0, 2], -1.0), 1.0), out=out[:, 1])
    np.arctan2(-m[:, 0, 1], m[:, 0, 0], out=out[:, 2])
    return out


def signs(kind: str, side: str) -> np.ndarray:
    """``(3,)`` the signs that turn the raw Cardan angles of a ``hip``, ``knee`` or ``ankle`` on ``side`` into the
    published ones (module docstring)."""
    s = side_sign(side)
    return np.array([-1.0 if kind == "knee" else 1.0, s, s])


def joint_angles_deg(kind: str, side: str, proximal: Pose, distal: Pose) -> np.ndarray:
    """``(F, 3)`` degrees (flexion, adduction, rotation) of a ``hip``, ``knee`` or ``ankle`` on ``side``."""
    return np.degrees(cardan_xyz(proximal.R, distal.R)) * signs(kind, side)


class JointAngles:
    """Every joint of ``markerset`` from the poses of ``segments`` (which must include every joint's two): called
    with their ``R`` ``(F, G, 3, 3)`` (G in the order of ``segments``), name → ``(F, 3)`` degrees, NaN where either
    segment is unknown; all joints in one batched :func:`cardan_xyz`."""

    def __init__(self, markerset: MarkerSet, segments: Sequence[str]):
        joints = markerset.joints
        self.names = tuple(joints)
        order = list(segments)
        self._proximal = np.array([order.index(j.proximal) for j in joints.values()], dtype=int)
        self._distal = np.array([order.index(j.distal) for j in joints.values()], dtype=int)
        distal = [markerset.segments[j.distal] for j in joints.values()]
        signed = np.array([signs(JOINT_KIND[d.builder], d.side) for d in distal]).reshape(-1, 3)  # (J, 3)
        self._degrees = np.degrees(signed)  # radians to signed degrees

    def __call__(self, R: np.ndarray) -> dict[str, np.ndarray]:
        F, J = len(R), len(self.names)
        raw = cardan_xyz(R[:, self._proximal].reshape(F * J, 3, 3), R[:, self._distal].reshape(F * J, 3, 3))
        degrees = raw.reshape(F, J, 3) * self._degrees
        return {name: degrees[:, j] for j, name in enumerate(self.names)}


def all_joint_angles_deg(markerset: MarkerSet, poses: Mapping[str, Pose]) -> dict[str, np.ndarray]:
    """Every joint of the marker set (:class:`JointAngles`) from the segments' ``poses``."""
    return JointAngles(markerset, list(poses))(np.stack([p.R for p in poses.values()], axis=1))
