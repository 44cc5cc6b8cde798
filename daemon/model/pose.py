"""Dynamic segment poses: the rigid fit of each segment's tracking markers to the subject's static calibration, and
the joint angles that follow. One stage object, :class:`SegmentModel`, serves the offline command (all frames at
once) and, later, the live pipeline (one frame at a time)."""

from __future__ import annotations

import dataclasses

import numpy as np

from . import rigid
from .angles import all_joint_angles_deg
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
        self._tracking = {seg: ([markerset.index(m) for m in cal.tracking], cal.reference())
                          for seg, cal in subject.segments.items()}

    def process(self, positions: np.ndarray) -> Kinematics:
        fits = {}
        for seg, (idx, ref) in self._tracking.items():
            measured = positions[:, idx]
            pose, residual = rigid.fit(ref, measured, min_markers=self.min_markers)
            used = np.isfinite(measured).all(axis=2).sum(axis=1)
            fits[seg] = SegmentFit(pose, residual, np.where(pose.valid, used, 0))
        angles = all_joint_angles_deg(self.markerset, {s: f.pose for s, f in fits.items()})
        return Kinematics(fits, angles)
