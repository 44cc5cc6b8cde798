"""The joints that tie a segment to its neighbours, for posing a segment seen in part (issue 22): shared by the
identification in any posture (:mod:`.acquire`) and the tracker (:mod:`.tracking`).

The marker set's joints make a tree (the pelvis at its root). Each joint ties the distal segment's origin (its LCS
origin: the hip centre for a thigh, the knee for a shank, the ankle for a foot) to a point fixed in the proximal
segment: Bell's hip centre of the pelvis on the thigh's side, the midpoint of the epicondyles in the thigh, of the
malleoli in the shank. A segment whose own markers seen fix no pose (a pelvis whose PSIS are hidden, a forefoot of
three markers on one line) is posed by them and those points of its neighbours (:func:`anchored_fit`): the root
by its children's origins, another segment by its origin where its parent places it.
"""

from __future__ import annotations

import numpy as np

from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.segments import BELL_HIP_CENTRE, side_sign
from mocapd.daemon.stages.model.subject import Subject


def joint_tree(markerset: MarkerSet, subject: Subject) -> dict[str, tuple[str, np.ndarray]]:
    """Each distal segment → (its proximal segment, the distal origin's place in the proximal LCS, mm), for the
    joints whose place ``subject``'s markers tell (the first joint of a segment that has several)."""
    tree: dict[str, tuple[str, np.ndarray]] = {}
    for joint in markerset.joints.values():
        place = _joint_place(markerset, subject, joint.proximal, joint.distal)
        if place is not None and joint.distal not in tree:
            tree[joint.distal] = (joint.proximal, place)
    return tree


def _joint_place(markerset: MarkerSet, subject: Subject, proximal: str, distal: str) -> np.ndarray | None:
    """Where the distal segment's origin sits in the proximal segment's LCS (mm), or None when the subject does not
    tell."""
    seg, prox = markerset.segments[distal], markerset.segments[proximal]
    local = subject.segments[proximal].markers_mm
    if seg.builder == "thigh" and prox.builder == "pelvis":
        ra, la = prox.landmarks["right_asis"], prox.landmarks["left_asis"]
        if ra not in local or la not in local:
            return None
        width = np.linalg.norm(np.subtract(local[ra], local[la]))
        mid = 0.5 * (np.array(local[ra]) + np.array(local[la]))  # the pelvis's origin (≈ 0)
        return mid + width * BELL_HIP_CENTRE * np.array([side_sign(seg.side), 1.0, 1.0])
    roles = {
        "shank": ("lateral_epicondyle", "medial_epicondyle"),
        "foot": ("lateral_malleolus", "medial_malleolus"),
    }.get(seg.builder)
    if roles is None:
        return None
    ends = [seg.landmarks[r] for r in roles]
    if not all(e in local for e in ends):
        return None
    return np.mean([local[e] for e in ends], axis=0)


def joint_weight(joint_mm: float, sigma_mm: float) -> int:
    """How many times a marker counts in :func:`anchored_fit` against a joint: (``joint_mm`` / ``sigma_mm``)², the
    ratio of their variances (a joint's spread ``joint_mm``, a marker's about its segment's geometry
    ``sigma_mm``), at least once."""
    return max(1, round((joint_mm / sigma_mm) ** 2))


def anchored_fit(
    reference: np.ndarray, local: np.ndarray, measured: np.ndarray, anchors: np.ndarray, weight: int
) -> rigid.Pose:
    """H poses of a segment fitted on its markers at ``reference`` (k, 3) mm in its LCS, seen at ``measured``
    (H, k, 3) mm in the GCS (NaN: not seen), and its neighbours' joint points at ``local`` (n, 3) mm in its LCS,
    at ``anchors`` (H, n, 3) mm in the GCS (NaN: none); each marker counts ``weight`` times
    (:func:`joint_weight`), as repeated rows. NaN where fewer than three points, or points on one line, are
    given."""
    return rigid.fit(
        np.concatenate([np.tile(reference, (weight, 1)), local]),
        np.concatenate([np.tile(measured, (1, weight, 1)), anchors], axis=1),
    )[0]
