"""Occlusion by the body: capsules between joint centres hide the markers behind them.

Each segment of the subject is a capsule (a cylinder with round ends) along its long axis: the pelvis across, from
the middle of the right ASIS and PSIS to that of the left ones, a thigh from hip to knee, a shank from knee to ankle, a foot from the ankle to the metatarsal heads,
plus a trunk above the pelvis. A capsule's radius is a fraction of the distance from its axis to the nearest marker
the segment carries, measured in the standing pose, so that markers sit outside the body and are hidden only by
what really lies between them and a camera.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.model.markerset import MarkerSet
from mocapd.daemon.model import segments

RADIUS_FRACTION = 0.8
"""A capsule's radius as a fraction of its nearest marker's distance from the axis."""
TRUNK_MM = (225.0, 450.0, 120.0)
"""The trunk capsule: from this height above the pelvis origin, to this one, with this radius (mm)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Capsules:
    """``start`` and ``end`` ``(F, K, 3)`` mm of K capsules' axes over F frames, and their ``radius_mm`` ``(K,)``;
    ``names`` ``(K,)``."""

    names: tuple[str, ...]
    start: np.ndarray
    end: np.ndarray
    radius_mm: np.ndarray


def _axes(markerset: MarkerSet, positions: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Capsule axes per segment, name → (start, end), each ``(F, 3)`` mm: joint centres from the landmarks, and the
    pelvis LCS for the hip centres (where the thighs start) and the trunk."""
    def at(m: str) -> np.ndarray:
        return positions[:, markerset.index(m)]

    out = {}
    hips: dict[str, np.ndarray] = {}
    for name, seg in markerset.segments.items():
        if seg.builder == "pelvis":
            lm = {role: at(m) for role, m in seg.landmarks.items()}
            pelvis = segments.pelvis(**lm)
            for side in ("right", "left"):
                hips[side] = segments.hip_centre(pelvis, lm["right_asis"], lm["left_asis"], side)
            out[name] = (0.5 * (lm["right_asis"] + lm["right_psis"]), 0.5 * (lm["left_asis"] + lm["left_psis"]))
            out["trunk"] = (pelvis.to_gcs(np.array([0.0, 0.0, TRUNK_MM[0]])),
                            pelvis.to_gcs(np.array([0.0, 0.0, TRUNK_MM[1]])))
    for name, seg in markerset.segments.items():
        lm = {role: at(m) for role, m in seg.landmarks.items()}
        if seg.builder == "thigh":
            out[name] = (hips[seg.side], 0.5 * (lm["lateral_epicondyle"] + lm["medial_epicondyle"]))
        elif seg.builder == "shank":
            out[name] = (0.5 * (lm["lateral_epicondyle"] + lm["medial_epicondyle"]),
                         0.5 * (lm["lateral_malleolus"] + lm["medial_malleolus"]))
        elif seg.builder == "foot":
            out[name] = (0.5 * (lm["lateral_malleolus"] + lm["medial_malleolus"]),
                         0.5 * (lm["first_metatarsal"] + lm["fifth_metatarsal"]))
    return out


class Body:
    """The capsules of a subject: radii from its ``standing`` pose ``(M, 3)`` mm, axes from any frames."""

    def __init__(self, markerset: MarkerSet, standing: np.ndarray):
        self.markerset = markerset
        still = _axes(markerset, standing[None])
        radius = {"trunk": TRUNK_MM[2]}
        for name in markerset.segments:
            a, b = still[name]
            idx = [markerset.index(m) for m in markerset.segment_markers(name)]
            radius[name] = RADIUS_FRACTION * point_segment_distance(standing[idx], a[0], b[0]).min()
        self.names = tuple(still)
        self.radius_mm = np.array([radius[n] for n in self.names])

    def capsules(self, positions: np.ndarray) -> Capsules:
        """The capsules over the frames of ``positions`` ``(F, M, 3)`` mm."""
        axes = _axes(self.markerset, positions)
        return Capsules(self.names, np.stack([axes[n][0] for n in self.names], axis=1),
                        np.stack([axes[n][1] for n in self.names], axis=1), self.radius_mm)


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` ``(..., 3)`` to the segment a–b (broadcast), mm."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Closest distance between segments p0–p1 and q0–q1, all ``(..., 3)`` broadcast together, mm."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(denom > 1e-9 * a * e, np.clip((b * f - c * e) / denom, 0.0, 1.0), 0.0)
        t = (b * s + f) / e
        s = np.where(t < 0, np.clip(-c / a, 0.0, 1.0), np.where(t > 1, np.clip((b - c) / a, 0.0, 1.0), s))
        t = np.clip(t, 0.0, 1.0)
    return np.linalg.norm(p0 + s[..., None] * d1 - (q0 + t[..., None] * d2), axis=-1)


def visible(camera_centres: np.ndarray, markers: np.ndarray, capsules: Capsules, frame: int,
            *, marker_radius_mm: float = 7.0) -> np.ndarray:
    """``(C, M)`` bool: marker m is visible from camera c in ``frame``: no capsule comes within its radius of the
    line of sight (which stops one marker radius short of the marker's centre). NaN markers are not visible."""
    cams = camera_centres[:, None, None, :]                    # (C, 1, 1, 3)
    pts = markers[None, :, None, :]                            # (1, M, 1, 3)
    sight = pts - cams
    length = np.linalg.norm(sight, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        near_end = pts - sight * (marker_radius_mm / length)
    a = capsules.start[frame][None, None]                      # (1, 1, K, 3)
    b = capsules.end[frame][None, None]
    gap = segment_segment_distance(cams, near_end, a, b)       # (C, M, K)
    hidden = (gap < capsules.radius_mm).any(axis=-1)
    return ~hidden & np.isfinite(markers).all(axis=1)[None, :]
