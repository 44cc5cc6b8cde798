"""Dynamic segment poses: the rigid fit of each segment's tracking markers to the subject's static calibration, and
the joint angles that follow. One stage object, :class:`SegmentModel`, serves the offline command (all frames at
once) and, later, the live pipeline (one frame at a time)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import rigid
from .angles import JointAngles
from .markerset import MarkerSet
from .subject import Subject


@dataclasses.dataclass(frozen=True, eq=False)
class SegmentFit:
    """One segment over F frames: its pose, the RMS residual ``(F,)`` mm of the fit, and the number of tracking
    markers used ``(F,)``. A segment is tracked in the frames where its pose is known."""

    pose: rigid.Pose
    residual_mm: np.ndarray
    markers_used: np.ndarray

    @property
    def tracked(self) -> np.ndarray:
        return self.pose.valid


@dataclasses.dataclass(frozen=True, eq=False)
class Kinematics:
    """Segment fits and joint angles ``(F, 3)`` degrees (flexion, adduction, rotation) over F frames."""

    segments: dict[str, SegmentFit]
    angles_deg: dict[str, np.ndarray]


class SegmentModel:
    """Markers → segment poses → joint angles, for a calibrated subject.

    ``process(positions)`` takes ``(F, M, 3)`` mm in the GCS, in marker-set order, NaN for unseen markers. A
    segment with fewer than ``min_markers`` visible tracking markers (or only collinear ones) is untracked in that
    frame: its pose, residual and angles are NaN, never guessed.
    """

    def __init__(self, markerset: MarkerSet, subject: Subject, *, min_markers: int = 3):
        subject.check(markerset, "subject")
        self.markerset = markerset
        self.subject = subject
        self.min_markers = min_markers
        self._names = list(subject.segments)
        cals = [subject.segments[seg] for seg in self._names]
        self._rows = np.concatenate([[markerset.index(m) for m in cal.tracking] for cal in cals]).astype(int)
        self._reference = np.concatenate([cal.reference() for cal in cals])  # (R, 3) in each LCS
        sizes = [len(cal.tracking) for cal in cals]
        self._member = np.repeat(np.eye(len(cals), dtype=bool), sizes, axis=1)  # (G, R)
        self._angles = JointAngles(markerset, self._names)

    def process(self, positions: np.ndarray) -> Kinematics:
        """All segments in all frames in one batched fit: each segment is a "frame" that sees only its own
        tracking markers."""
        measured = np.asarray(positions, dtype=float)[:, self._rows]  # (F, R, 3)
        F, G = len(measured), len(self._names)
        stacked = np.where(self._member[None, :, :, None], measured[:, None], np.nan)  # (F, G, R, 3)
        pose, residual = rigid.fit(self._reference, stacked.reshape(F * G, -1, 3), min_markers=self.min_markers)
        R, O = pose.R.reshape(F, G, 3, 3), pose.O.reshape(F, G, 3)
        residual = residual.reshape(F, G)
        seen = np.isfinite(measured.sum(axis=2)).astype(float)  # (F, R)
        used = np.where(np.isfinite(residual), seen @ self._member.T, 0).astype(int)  # (F, G); NaN: no pose
        fits = {
            seg: SegmentFit(rigid.Pose(R[:, g], O[:, g]), residual[:, g], used[:, g])
            for g, seg in enumerate(self._names)
        }
        return Kinematics(fits, self._angles(R))
