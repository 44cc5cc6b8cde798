"""Occlusion by the body: capsules between joint centres hide the markers behind them.

Each segment of the subject is a capsule (a cylinder with round ends) along its long axis: the pelvis across, from
the middle of the right ASIS and PSIS to that of the left ones, a thigh from hip to knee, a shank from knee to ankle, a
foot from the ankle to the metatarsal heads, plus a trunk above the pelvis. A capsule's radius is a fraction of the
distance from its axis to the nearest marker the segment carries, measured in the standing pose, so that markers sit
outside the body and are hidden only by what really lies between them and a camera.

An occluder (:class:`OccluderSpec`) is another person walking through the volume: one upright capsule, which hides
what is behind it as the body's capsules do and reflects nothing.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.stages.model import segments
from mocapd.daemon.stages.model.markerset import MarkerSet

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


@dataclasses.dataclass(frozen=True)
class OccluderSpec:
    """A person walking through the volume (``[[occluders]]``): an upright capsule ``radius_mm`` round and
    ``height_mm`` tall, round ends included, standing on the floor, whose axis walks in a straight line from
    ``from_mm`` to ``to_mm`` (x, y on the floor, mm) at ``speed_mm_s``, from session time ``start_s`` until it gets
    there (:attr:`window_s`); before and after, it is not in the volume. The default path is 1 m behind the middle
    of the volume (y = −1 m), across it from x = −2.5 m to +2.5 m: on the default rig it passes between the subject
    at the middle and cam7, cam0, cam1 (``docs/simulator.md``)."""

    start_s: float = config.setting(0.0, ge=0)
    from_mm: tuple[float, float] = (-2500.0, -1000.0)
    to_mm: tuple[float, float] = (2500.0, -1000.0)
    speed_mm_s: float = config.setting(1300.0, gt=0)
    """Walking pace."""
    radius_mm: float = config.setting(250.0, gt=0)
    """Half a person's shoulder width."""
    height_mm: float = config.setting(1800.0, gt=0)

    @property
    def window_s(self) -> tuple[float, float]:
        """The session times (s) at which it sets off from ``from_mm`` and reaches ``to_mm``."""
        length = float(np.hypot(self.to_mm[0] - self.from_mm[0], self.to_mm[1] - self.from_mm[1]))
        return self.start_s, self.start_s + length / self.speed_mm_s


def occluders_at(occluders: tuple[OccluderSpec, ...], t_s: float) -> Capsules:
    """The capsules ``(1, K, 3)`` of the K ``occluders`` that are in the volume at session time ``t_s`` (K may be
    0), named ``occluder0``... by their place in ``occluders``."""
    names, start, end, radius = [], [], [], []
    for i, o in enumerate(occluders):
        first, last = o.window_s
        if not first <= t_s <= last:
            continue
        w = (t_s - first) / (last - first) if last > first else 1.0
        x, y = (1 - w) * np.array(o.from_mm) + w * np.array(o.to_mm)
        names.append(f"occluder{i}")
        start.append((x, y, o.radius_mm))
        end.append((x, y, o.height_mm - o.radius_mm))
        radius.append(o.radius_mm)
    return Capsules(
        tuple(names),
        np.array(start, float).reshape(1, -1, 3),
        np.array(end, float).reshape(1, -1, 3),
        np.array(radius, float),
    )


def joined(first: Capsules, *more: Capsules) -> Capsules:
    """The capsules of ``first`` and then of each of ``more`` (over the same frames)."""
    if not more:
        return first
    every = (first, *more)
    return Capsules(
        sum((c.names for c in every), ()),
        np.concatenate([c.start for c in every], axis=1),
        np.concatenate([c.end for c in every], axis=1),
        np.concatenate([c.radius_mm for c in every]),
    )


def _landmarks(markerset: MarkerSet) -> dict[str, dict[str, int]]:
    """Segment name → its landmarks' roles → their markers' indices."""
    return {
        name: {role: markerset.index(m) for role, m in seg.landmarks.items()}
        for name, seg in markerset.segments.items()
    }


def _axes(
    markerset: MarkerSet, landmarks: dict[str, dict[str, int]], positions: np.ndarray
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Capsule axes per segment, name → (start, end), each ``(F, 3)`` mm: joint centres from the landmarks (as
    :func:`_landmarks` gives them), and the pelvis LCS for the hip centres (where the thighs start) and the trunk."""
    out = {}
    hips: dict[str, np.ndarray] = {}
    for name, seg in markerset.segments.items():
        if seg.builder == "pelvis":
            lm = {role: positions[:, i] for role, i in landmarks[name].items()}
            pelvis = segments.pelvis(**lm)
            for side in ("right", "left"):
                hips[side] = segments.hip_centre(pelvis, lm["right_asis"], lm["left_asis"], side)
            out[name] = (0.5 * (lm["right_asis"] + lm["right_psis"]), 0.5 * (lm["left_asis"] + lm["left_psis"]))
            out["trunk"] = (
                pelvis.to_gcs(np.array([0.0, 0.0, TRUNK_MM[0]])),
                pelvis.to_gcs(np.array([0.0, 0.0, TRUNK_MM[1]])),
            )
    for name, seg in markerset.segments.items():
        lm = {role: positions[:, i] for role, i in landmarks[name].items()}
        if seg.builder == "thigh":
            out[name] = (hips[seg.side], 0.5 * (lm["lateral_epicondyle"] + lm["medial_epicondyle"]))
        elif seg.builder == "shank":
            out[name] = (
                0.5 * (lm["lateral_epicondyle"] + lm["medial_epicondyle"]),
                0.5 * (lm["lateral_malleolus"] + lm["medial_malleolus"]),
            )
        elif seg.builder == "foot":
            out[name] = (
                0.5 * (lm["lateral_malleolus"] + lm["medial_malleolus"]),
                0.5 * (lm["first_metatarsal"] + lm["fifth_metatarsal"]),
            )
    return out


class Body:
    """The capsules of a subject: radii from its ``standing`` pose ``(M, 3)`` mm, axes from any frames."""

    def __init__(self, markerset: MarkerSet, standing: np.ndarray):
        self.markerset = markerset
        self._landmarks = _landmarks(markerset)
        still = _axes(markerset, self._landmarks, standing[None])
        radius = {"trunk": TRUNK_MM[2]}
        for name in markerset.segments:
            a, b = still[name]
            idx = [markerset.index(m) for m in markerset.segment_markers(name)]
            radius[name] = RADIUS_FRACTION * point_segment_distance(standing[idx], a[0], b[0]).min()
        self.names = tuple(still)
        self.radius_mm = np.array([radius[n] for n in self.names])

    def capsules(self, positions: np.ndarray) -> Capsules:
        """The capsules over the frames of ``positions`` ``(F, M, 3)`` mm."""
        axes = _axes(self.markerset, self._landmarks, positions)
        return Capsules(
            self.names,
            np.stack([axes[n][0] for n in self.names], axis=1),
            np.stack([axes[n][1] for n in self.names], axis=1),
            self.radius_mm,
        )


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` ``(..., 3)`` to the segment a–b (broadcast), mm."""
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)


def visible(
    camera_centres: np.ndarray,
    markers: np.ndarray,
    capsules: Capsules,
    frame: int,
    *,
    marker_radius_mm: float | np.ndarray = 7.0,
) -> np.ndarray:
    """``(C, M)`` bool: marker m is visible from camera c (centres ``(C, 3)`` mm; ``markers`` ``(M, 3)`` mm) in
    ``frame``: no capsule comes within its radius of the line of sight (which stops one marker radius short of the
    marker's centre; ``marker_radius_mm`` one for all, or ``(M,)`` mm each). NaN markers are not visible. The lines
    of sight and the capsules' axes meet only through their dot products, ``(C, M, K)`` numbers, never
    ``(C, M, K, 3)`` vectors."""
    sight = markers[None] - camera_centres[:, None]  # (C, M, 3)
    length = np.sqrt(np.einsum("cmi,cmi->cm", sight, sight))
    with np.errstate(invalid="ignore", divide="ignore"):
        d1 = sight * (1 - marker_radius_mm / length)[..., None]  # from the camera to the marker's near side
    q0 = capsules.start[frame]  # (K, 3)
    d2 = capsules.end[frame] - q0
    r = camera_centres[:, None] - q0  # (C, K, 3)
    gap_sq = closest_approach_sq(
        a=np.square(length - marker_radius_mm)[..., None],  # d1·d1, (C, M, 1)
        b=d1 @ d2.T,  # d1·d2, (C, M, K)
        c=d1 @ r.transpose(0, 2, 1),  # d1·r, (C, M, K)
        e=np.einsum("ki,ki->k", d2, d2),  # d2·d2, (K,)
        f=np.einsum("cki,ki->ck", r, d2)[:, None],  # d2·r, (C, 1, K)
        rr=np.einsum("cki,cki->ck", r, r)[:, None],
    )  # r·r, (C, 1, K)
    hidden = (gap_sq < np.square(capsules.radius_mm)).any(axis=-1)
    return ~hidden & np.isfinite(markers).all(axis=1)[None, :]


def closest_approach_sq(*, a, b, c, e, f, rr) -> np.ndarray:
    """The squared closest distance (mm²) between the segments ``p0 + s·d1`` and ``q0 + t·d2`` (s, t in [0, 1]),
    from the dot products ``a = d1·d1``, ``b = d1·d2``, ``c = d1·r``, ``e = d2·d2``, ``f = d2·r``, ``rr = r·r``
    with ``r = p0 − q0`` (arrays broadcast together; Ericson, *Real-Time Collision Detection*, 5.1.9)."""
    denom = a * e - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(np.where(denom > 1e-9 * a * e, (b * f - c * e) / denom, 0.0), 0.0, 1.0)  # the lines' closest
        t = (b * s + f) / e
        t_in = np.clip(t, 0.0, 1.0)
        s = np.where(t_in != t, np.clip((t_in * b - c) / a, 0.0, 1.0), s)  # t off the segment: s for its end
    return rr + s * (s * a + 2 * (c - t_in * b)) + t_in * (t_in * e - 2 * f)
