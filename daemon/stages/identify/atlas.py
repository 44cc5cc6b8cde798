"""Where a marker set's markers sit on a standing person: the template the static labelling starts from.

The template is a reference subject standing in the standard pose, facing +Y (body frame: x to the right, y
anterior, z up, mm, origin on the floor below the midpoint of the ASIS). It knows the usual anatomical landmarks by
name (the seed's names, the Cortex ones of ``bmc-cortex`` and the Plug-in Gait ones), as offsets from a joint
centre. A marker set's markers are placed from the marker set itself, first match wins:

1. a marker with ``position_mm`` (a rigid cluster) at that place in the LCS of the segment it tracks, the segment
   standing as the builders of :mod:`mocapd.daemon.stages.model.segments` make it from the template's landmarks;
2. a marker that is a segment's landmark (a builder role) at the template's landmark of that role;
3. a marker whose name, or an alias, without its side prefix (``R``, ``L``, ``R.``, ``L_``...) is a landmark here;
4. otherwise nowhere (NaN): the labelling then knows only the segment it belongs to.

The side of a marker comes from its segment (thighs, shanks, feet), its pelvis role, or else its name's prefix.
The reference subject's numbers are round anthropometric values (mid-ASIS 950 mm above the floor, about a
1.75 m adult), good to a few centimetres: the labelling scales them to the subject and refits each segment.
"""

from __future__ import annotations

import re

import numpy as np

from mocapd.daemon.stages.model import segments
from mocapd.daemon.stages.model.markerset import MarkerSet

PELVIS_HEIGHT_MM = 950.0
"""The reference subject's mid-ASIS height above the floor."""
INTER_ASIS_MM = 240.0
JOINTS_MM = {"pelvis": (0.0, 0.0, PELVIS_HEIGHT_MM), "knee": (88.0, -10.0, 480.0), "ankle": (88.0, -15.0, 70.0)}
"""Joint centres of the right side (the pelvis: the mid-ASIS point); the hip centre follows from Bell's formula."""
LANDMARKS_MM = {
    # name: (joint, offset from it on the right side, mm; how much it varies between people and labs, mm)
    "ASIS": ("pelvis", (120.0, 0.0, 0.0), 25.0),
    "PSIS": ("pelvis", (45.0, -160.0, 0.0), 25.0),
    "IC": ("pelvis", (135.0, -70.0, 55.0), 50.0),
    "SACR": ("pelvis", (0.0, -170.0, 0.0), 30.0),
    "GTR": ("hip", (80.0, 0.0, -25.0), 60.0),
    "THI": ("hip", (85.0, 0.0, -230.0), 80.0),
    "LK": ("knee", (50.0, 0.0, 0.0), 25.0),
    "MK": ("knee", (-50.0, 0.0, 0.0), 25.0),
    "HF": ("knee", (45.0, -15.0, -60.0), 30.0),
    "TT": ("knee", (0.0, 45.0, -70.0), 30.0),
    "TIB": ("knee", (80.0, 0.0, -210.0), 80.0),
    "LA": ("ankle", (40.0, -5.0, -5.0), 25.0),
    "MA": ("ankle", (-40.0, 5.0, 10.0), 25.0),
    "HEEL": ("ankle", (0.0, -60.0, -40.0), 25.0),
    "MT1": ("ankle", (-40.0, 140.0, -45.0), 25.0),
    "MT2": ("ankle", (-10.0, 150.0, -45.0), 25.0),
    "MT5": ("ankle", (40.0, 120.0, -40.0), 25.0),
}
CLUSTER_SIGMA_MM = 30.0
"""How far a rigid cluster's marker may be from its template place before its segment is fitted (the segment's
place varies between people; the cluster's shape does not)."""
UNPLACED_SIGMA_MM = 100.0
"""The spread given to a marker the atlas cannot place (put at its segment's centre)."""
SYNONYMS = {
    "KNE": "LK",
    "KNEE": "LK",
    "ANK": "LA",
    "ANKLE": "LA",
    "HEE": "HEEL",
    "ASI": "ASIS",
    "PSI": "PSIS",
    "TOE": "MT2",
    "ILIACCREST": "IC",
    "KNEEMEDIAL": "MK",
    "ANKLEMEDIAL": "MA",
    "MKNE": "MK",
    "MED": "MA",
}
"""Other names of the landmarks above (upper case, punctuation removed)."""
ROLES = {
    "right_asis": ("ASIS", "right"),
    "left_asis": ("ASIS", "left"),
    "right_psis": ("PSIS", "right"),
    "left_psis": ("PSIS", "left"),
    "lateral_epicondyle": ("LK", None),
    "medial_epicondyle": ("MK", None),
    "lateral_malleolus": ("LA", None),
    "medial_malleolus": ("MA", None),
    "first_metatarsal": ("MT1", None),
    "fifth_metatarsal": ("MT5", None),
}
"""The landmark of each builder role (``segments.ROLES``), and its side where the role says it."""
_SIDE = re.compile(r"^(?P<side>[RL])(?:[._\s-]?)(?P<rest>.+)$", re.IGNORECASE)


def landmark_mm(name: str, side: str | None) -> np.ndarray:
    """The reference subject's landmark ``name`` (a key of :data:`LANDMARKS_MM`) on ``side`` (None: the midline),
    (3,) mm in the body frame."""
    joint, offset, _ = LANDMARKS_MM[name]
    sign = -1.0 if side == "left" else 1.0
    mirror = np.array([sign, 1.0, 1.0])
    if joint == "pelvis":
        base = np.array(JOINTS_MM["pelvis"])
    elif joint == "hip":
        base = np.array(JOINTS_MM["pelvis"]) + INTER_ASIS_MM * segments.BELL_HIP_CENTRE * mirror
    else:
        base = np.array(JOINTS_MM[joint]) * mirror
    return base + np.array(offset) * mirror


def _lookup(label: str) -> tuple[str | None, str | None]:
    """(landmark, side) for a marker name or alias: the landmark it names, and the side its prefix gives."""
    bare = re.sub(r"[^A-Z0-9]", "", label.upper())
    if bare in LANDMARKS_MM or bare in SYNONYMS:
        return SYNONYMS.get(bare, bare), None
    m = _SIDE.match(label.strip())
    if m:
        rest = re.sub(r"[^A-Z0-9]", "", m.group("rest").upper())
        side = "right" if m.group("side").upper() == "R" else "left"
        if rest in LANDMARKS_MM or rest in SYNONYMS:
            return SYNONYMS.get(rest, rest), side
    return None, None


def _name_side(label: str) -> str | None:
    m = _SIDE.match(label.strip())
    return None if m is None else ("right" if m.group("side").upper() == "R" else "left")


def owners(markerset: MarkerSet) -> dict[str, str]:
    """Each marker's segment: the one it tracks, else the first that carries it (marker-set order)."""
    out = {m: seg for seg, d in markerset.segments.items() for m in d.tracking}
    for seg in markerset.segments:
        for m in markerset.segment_markers(seg):
            out.setdefault(m, seg)
    return out


def placers(markerset: MarkerSet) -> dict[str, str]:
    """For each marker, the segment carrying it whose origin it is nearest to in the reference subject: the one
    whose fit places it best (a knee marker by the shank, whose origin is the knee, rather than by the thigh)."""
    poses = _standing_poses(markerset)
    places = dict(zip(markerset.names, template(markerset)[0]))
    out = {}
    for seg in markerset.segments:
        for m in markerset.segment_markers(seg):
            d = np.linalg.norm(places[m] - poses[seg].O[0])
            if m not in out or d < out[m][1]:
                out[m] = (seg, d)
    return {m: seg for m, (seg, _) in out.items()}


def template(markerset: MarkerSet) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) mm: where the reference subject, standing facing +Y, carries each marker of ``markerset`` (NaN where
    the atlas cannot tell; see the module docstring); and (M,) mm how far a person's marker may be from there."""
    owner = owners(markerset)
    out = np.full((len(markerset.names), 3), np.nan)
    sigma = np.full(len(markerset.names), UNPLACED_SIGMA_MM)
    poses = _standing_poses(markerset)
    for i, name in enumerate(markerset.names):
        marker = markerset.markers[name]
        seg = owner.get(name)
        segdef = markerset.segments[seg] if seg else None
        if marker.position_mm is not None and seg is not None and name in segdef.tracking:
            out[i], sigma[i] = poses[seg].to_gcs(np.array(marker.position_mm))[0], CLUSTER_SIGMA_MM
            continue
        roles = [
            (ROLES[r][0], ROLES[r][1] or s.side)
            for s in markerset.segments.values()
            for r, m in s.landmarks.items()
            if m == name
        ]
        if roles:  # (a marker given two roles, both PSIS say, sits between them)
            out[i] = np.mean([landmark_mm(landmark, side) for landmark, side in roles], axis=0)
            sigma[i] = max(LANDMARKS_MM[landmark][2] for landmark, _ in roles)
            continue
        for label in (name, *marker.aliases):
            landmark, side = _lookup(label)
            if landmark is not None:
                side = (segdef.side if segdef is not None and segdef.side else None) or side or _name_side(name)
                out[i], sigma[i] = landmark_mm(landmark, side), LANDMARKS_MM[landmark][2]
                break
    return out, sigma


def _standing_poses(markerset: MarkerSet):
    """Each segment's pose in the reference subject's standing pose (one frame), from the atlas's landmarks."""
    positions = np.full((1, len(markerset.names), 3), np.nan)
    for seg in markerset.segments.values():
        for role, name in seg.landmarks.items():
            landmark, side = ROLES[role]
            positions[0, markerset.index(name)] = landmark_mm(landmark, side or seg.side)
    return markerset.build(positions)
