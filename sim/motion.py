"""A simulated subject: the markers of a marker set, moved by a real recorded trial.

The trial (TRC/C3D, read through its own marker set, e.g. the bundled BMC ``walk1`` with ``bmc-cortex``) gives the
anatomical landmarks. The segments are built from them frame by frame with the model of ``mocapd.daemon.stages.model``,
and the markers the trial lacks but the target marker set places on a rigid cluster (``position_mm``: the thigh and
shank plates of ``lower-extremity``) are attached rigidly to those segments. Markers of the same name (or alias)
that the trial holds are copied. The walk is turned to face +Y, as the standing pose does.

For hours of live simulation the walk is a treadmill walk: the forward progression is removed and the trial loops
between the two frames whose postures match best, so the subject stays in the volume and moves continuously. A
standing pose for the static calibration is composed from the same subject: segments upright, feet flat.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from mocapd.daemon.core.errors import ConfigError
from mocapd.daemon.io.trials import Trial
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.rigid import Pose
from mocapd.daemon.stages.model.segments import BELL_HIP_CENTRE, side_sign
from mocapd.daemon.stages.model.subject import calibrate

log = logging.getLogger(__name__)

MIN_LOOP_S = 0.8
"""The shortest loop the walk may use, s (at least one stride)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Motion:
    """Marker trajectories in a target marker set: ``positions`` ``(F, M, 3)`` mm, GCS, NaN where a marker is
    absent; sampled at ``rate_hz``; played from frame ``loop[0]`` to ``loop[1]`` (exclusive) and round again."""

    markerset: MarkerSet
    positions: np.ndarray
    rate_hz: float
    loop: tuple[int, int]
    progression_mm_s: float = 0.0
    """The walking speed the treadmill took out (mm/s, along +Y once turned): what a walk through the volume adds
    back."""

    @property
    def period_s(self) -> float:
        return (self.loop[1] - self.loop[0]) / self.rate_hz

    def at(self, t_s: float | np.ndarray) -> np.ndarray:
        """Marker positions at time ``t_s`` (s; scalar → ``(M, 3)``, ``(T,)`` → ``(T, M, 3)``), linearly
        interpolated between frames, looping."""
        return self.sample(self.positions, t_s)

    def sample(self, values: np.ndarray, t_s: float | np.ndarray) -> np.ndarray:
        """``values`` ``(F, ...)``, one per frame of this motion (its positions, or what is computed from them), at
        time ``t_s`` (s; scalar → ``(...)``, ``(T,)`` → ``(T, ...)``), linearly interpolated between frames,
        looping."""
        t = np.asarray(t_s, dtype=float)
        a, b = self.loop
        phase = np.mod(t * self.rate_hz, b - a)
        lo = np.floor(phase).astype(int)
        frac = (phase - lo).reshape(t.shape + (1,) * (values.ndim - 1))
        i0 = a + lo
        i1 = np.where(lo + 1 >= b - a, a, i0 + 1)  # the loop's last frame blends into its first
        return (1 - frac) * values[i0] + frac * values[i1]


def from_trial(
    trial: Trial, source: MarkerSet, target: MarkerSet, *, centre_mm=(0.0, 0.0), treadmill: bool = True
) -> Motion:
    """The target marker set's markers moved by ``trial`` (read with ``source``). With ``treadmill``, the
    progression is removed and the walk loops; the markers' mean is centred on ``centre_mm`` (x, y)."""
    src = source.positions(trial)  # (F, Ms, 3) GCS
    poses = source.build(src)
    out = np.full((trial.n_frames, len(target.names), 3), np.nan)
    owner = {m: seg for seg, s in target.segments.items() for m in s.tracking}
    for i, name in enumerate(target.names):
        aliases = (name, *target.markers[name].aliases)
        copied = next(
            (source.index(a) for a in aliases if a in source.markers and np.isfinite(src[:, source.index(a)]).any()),
            None,
        )
        nominal = target.markers[name].position_mm
        if copied is not None:
            out[:, i] = src[:, copied]
        elif nominal is not None and owner.get(name) in poses:
            out[:, i] = poses[owner[name]].to_gcs(np.array(nominal))
        else:
            raise ConfigError(
                f"simulated subject: marker {name} of {target.name} is neither in {source.name} nor "
                f"placed on a segment (position_mm)"
            )
    loop = (0, trial.n_frames)
    speed = 0.0
    if treadmill:
        pelvis = next(s for s, d in source.segments.items() if d.builder == "pelvis")
        origin = poses[pelvis].O
        ok = np.isfinite(origin).all(axis=1)
        slope = np.polyfit(trial.times_s[ok], origin[ok, :2], 1)[0]  # (2,) mm/s of progression
        speed = float(np.linalg.norm(slope))
        out[..., :2] -= trial.times_s[:, None, None] * slope
        loop = best_loop(out, int(np.ceil(MIN_LOOP_S * trial.rate_hz)))
        a, b = loop
        # What a straight-line fit of the progression leaves (speed changes) is taken out of the loop linearly,
        # so that the subject is where it started when the loop wraps.
        residual_drift = np.nanmean(out[b] - out[a], axis=0)
        out[a : b + 1] -= np.linspace(0.0, 1.0, b - a + 1)[:, None, None] * residual_drift
    # Face +Y, as the standing pose does, so that the blend from standing to walking turns no one round.
    pelvis = target.build(out[loop[0] : loop[1]])[next(s for s, d in target.segments.items() if d.builder == "pelvis")]
    heading = np.nanmean(pelvis.R[:, 1, :2], axis=0)  # the pelvis's anterior axis, (x, y)
    turn = np.arctan2(heading[0], heading[1])  # rotate by this about Z to face +Y
    c, s = np.cos(turn), np.sin(turn)
    out[..., :2] = out[..., :2] @ np.array([[c, s], [-s, c]])  # row vectors: p @ R(turn)ᵀ
    out[..., :2] += np.array(centre_mm) - np.nanmean(out[loop[0] : loop[1], :, :2], axis=(0, 1))
    log.info(
        "simulated walk from %s: loop over frames %d-%d (%.2f s)",
        trial.source,
        *loop,
        (loop[1] - loop[0]) / trial.rate_hz,
    )
    return Motion(target, out, trial.rate_hz, loop, speed)


def best_loop(positions: np.ndarray, min_frames: int) -> tuple[int, int]:
    """Frames ``(a, b)``, ``b − a >= min_frames``, whose postures (positions with the mean removed) match best,
    so that frame ``b`` can be replaced by frame ``a`` with the least jump."""
    ok = np.isfinite(positions).all(axis=2).all(axis=0)
    p = positions[:, ok]
    p = p - p.mean(axis=1, keepdims=True)
    flat = p.reshape(len(p), -1)
    sq = (flat**2).sum(axis=1)
    dist = sq[:, None] + sq[None, :] - 2 * flat @ flat.T
    gap = np.arange(len(p))[None, :] - np.arange(len(p))[:, None]
    dist[gap < min_frames] = np.inf
    a, b = np.unravel_index(np.argmin(dist), dist.shape)
    return int(a), int(b)


def standing(motion: Motion, *, floor_mm: float = 7.0) -> np.ndarray:
    """A standing pose ``(M, 3)`` mm of the same subject: pelvis level and facing +Y, thighs and shanks upright,
    feet flat, the lowest foot marker ``floor_mm`` above the floor, centred where the walk is."""
    ms = motion.markerset
    frames = motion.positions[motion.loop[0] : motion.loop[1]]
    subject = calibrate(ms, frames)
    local = {seg: cal.markers_mm for seg, cal in subject.segments.items()}

    def centre(seg: str, a: str, b: str) -> np.ndarray:
        return 0.5 * (np.array(local[seg][a]) + np.array(local[seg][b]))

    upright = np.eye(3)[None]
    poses: dict[str, Pose] = {}
    pelvis = next(s for s, d in ms.segments.items() if d.builder == "pelvis")
    poses[pelvis] = Pose(upright, np.zeros((1, 3)))
    asis = ms.segments[pelvis].landmarks
    width = np.linalg.norm(np.subtract(local[pelvis][asis["right_asis"]], local[pelvis][asis["left_asis"]]))
    for seg in ms.order():
        d = ms.segments[seg]
        if d.builder == "thigh":
            hip = width * BELL_HIP_CENTRE * np.array([side_sign(d.side), 1.0, 1.0])
            poses[seg] = Pose(upright, poses[pelvis].to_gcs(hip))
    for seg, d in ms.segments.items():
        lm = d.landmarks
        if d.builder == "shank":
            thigh = next(j.proximal for j in ms.joints.values() if j.distal == seg)
            knee = centre(thigh, lm["lateral_epicondyle"], lm["medial_epicondyle"])
            poses[seg] = Pose(upright, poses[thigh].to_gcs(knee))
    for seg, d in ms.segments.items():
        lm = d.landmarks
        if d.builder == "foot":
            shank = next(j.proximal for j in ms.joints.values() if j.distal == seg)
            ankle = poses[shank].to_gcs(centre(shank, lm["lateral_malleolus"], lm["medial_malleolus"]))
            poses[seg] = Pose(_flat_foot(local[seg], d.tracking)[None], ankle)
    out = np.full((len(ms.names), 3), np.nan)
    for seg in ms.order():  # proximal segments first; the tracking owner last
        for m, p in local[seg].items():
            if np.isnan(out[ms.index(m)]).all() or m in ms.segments[seg].tracking:
                out[ms.index(m)] = poses[seg].to_gcs(np.array(p))[0]
    feet = [ms.index(m) for d in ms.segments.values() if d.builder == "foot" for m in d.tracking]
    centre_xy = np.nanmean(motion.positions[motion.loop[0] : motion.loop[1], :, :2], axis=(0, 1))
    out[:, :2] += centre_xy - np.nanmean(out[:, :2], axis=0)
    out[:, 2] += floor_mm - np.nanmin(out[feet, 2])
    return out


def _flat_foot(markers_mm: dict, tracking: tuple[str, ...]) -> np.ndarray:
    """The foot's GCS → LCS rotation for a foot standing flat, facing +Y: turned about its x axis until its tracking
    markers' lowest heel-to-toe line is level. A foot LCS has k pointing back, so the level pose is
    ``rows (x, z, −y)`` of the GCS, tilted by the angle that levels the markers."""
    pts = np.array([markers_mm[m] for m in tracking])
    # In the foot LCS the sole runs along the markers' lowest y-z line: level it by rotating about x.
    heel = pts[np.argmax(pts[:, 2])]  # furthest back (k points back)
    toe = pts[np.argmin(pts[:, 2])]
    dy, dz = toe[1] - heel[1], toe[2] - heel[2]
    tilt = np.arctan2(dy, -dz)  # angle of the heel→toe line above the foot's −k
    c, s = np.cos(tilt), np.sin(tilt)
    # Foot axes in the GCS: i = X; j and k in the Y-Z plane, with −k (forward) tilted down by `tilt` so that the
    # heel→toe line is horizontal.
    forward = np.array([0.0, c, -s])  # −k
    up = np.array([0.0, s, c])  # j
    return np.stack([[1.0, 0.0, 0.0], up, -forward])
