"""Centroids → labelled 3-D markers: the correspondence and identification stages wired together, the same for the
live daemon and the offline ``mocapd reconstruct`` command.

The tracker's predictions for a frame go to the correspondence stage with that frame's centroids, which is how a
prediction resolves what two cameras alone cannot (:mod:`mocapd.daemon.reconstruct.correspond`).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np

from ..calibration.calfile import Calibration
from ..config import CorrespondConfig, LabellingConfig, TrackingConfig
from ..model.markerset import MarkerSet
from ..model.subject import Subject, calibrate
from ..reconstruct.correspond import Reconstructor
from .acquire import Identification, SubjectIdentifier
from .labelling import StaticLabeller, StaticLabels
from .tracking import LabelledMarkers, Tracker, sources

log = logging.getLogger(__name__)

LABEL_FROM_FRAMES = 10
"""The static pose is labelled in the frame with the most points among its first frames, this many."""
LOST_FRACTION = 0.5
"""With a subject, a frame set in which fewer than this fraction of its segments are tracked is identified from
nothing (:mod:`.acquire`): at start, when the subject walks in, after a loss."""
MIN_SEGMENTS = 2
"""An identification is taken when it finds at least this many segments, and more labels than the tracker has."""
RETRY_FRAMES = 5
"""While the subject is tracked but some of its segments are not, they are identified every this many frame sets
(their labels taken where the tracker has left the points free)."""


class MarkerPipeline:
    """``process(centroids) -> LabelledMarkers`` for one frame set (per camera, a
    :class:`~mocapd.daemon.detect.Centroids` or its ``uv_px``, in the calibration's camera order).

    Start it with a subject (an earlier static calibration), or with :meth:`calibrate_static` on the frame sets of a
    static trial. With a subject, a frame set in which the subject is not tracked (:data:`LOST_FRACTION`) is
    identified from the subject's own geometry in any posture (:class:`.acquire.SubjectIdentifier`), and tracking
    goes on from there: no standing start is needed."""

    def __init__(self, calibration: Calibration, markerset: MarkerSet, *, subject: Subject | None = None,
                 correspond: CorrespondConfig = CorrespondConfig(), labelling: LabellingConfig = LabellingConfig(),
                 tracking: TrackingConfig = TrackingConfig()):
        self.markerset = markerset
        self.reconstructor = Reconstructor(calibration, correspond)
        self.labeller = StaticLabeller(markerset, labelling)
        self.tracker = Tracker(markerset, subject, tracking)
        self.subject = subject
        self.static_labels: StaticLabels | None = None
        """The labels of the static pose, after :meth:`calibrate_static` ..."""
        self.static_positions = np.zeros((0, len(markerset.names), 3))
        """... and the labelled markers (F, M, 3) mm of its frames."""
        self.identifier = None if subject is None else SubjectIdentifier(markerset, subject)
        self.acquisitions = 0
        """How many times the subject was identified from nothing (:attr:`identifier`) ..."""
        self.reacquisitions = 0
        """... of them after it had been identified (after a loss) ..."""
        self.segments_reacquired = 0
        """... and how many times a segment lost while others were tracked was identified again."""
        self.source: str | None = None
        """How the labels tracked were obtained at first: ``static`` (:meth:`label_static`) or ``subject`` (from the
        subject's geometry); None before."""
        self.last_identification: Identification | None = None
        self._since_try = 0
        self._new_source: str | None = None
        """The source of the labels the next frame set carries over from outside it (``static``)."""

    @property
    def identified(self) -> bool:
        """Whether there are labels to track: the static pose labelled, or the subject identified."""
        return self.static_labels is not None or self.acquisitions > 0

    @property
    def held(self) -> bool:
        """Whether the subject's labels are held now: identified (:attr:`identified`), and with a subject, a segment
        of it tracked in the last frame set."""
        return self.identified and (self.subject is None or bool(self.tracker.tracked.any()))

    def process(self, centroids: Sequence) -> LabelledMarkers:
        tracker = self.tracker
        markers = self.reconstructor.process(centroids, tracker.prediction, tracker.prediction_gate_mm)
        labelled = tracker.process(markers)
        if self._new_source is not None:
            labelled = labelled.with_source(self._new_source, labelled.source == "tracked")
            self._new_source = None
        if self.identifier is None or len(markers) < 3:
            return labelled
        tracked = tracker.tracked
        self._since_try += 1
        if tracked.sum() < LOST_FRACTION * len(tracked):
            labelled = self._identify(labelled)
        elif not tracked.all() and self._since_try >= RETRY_FRAMES:
            labelled = self._identify_lost(labelled, tracked)
        return labelled

    def _identify_lost(self, labelled: LabelledMarkers, tracked: np.ndarray) -> LabelledMarkers:
        """Identify the frame's free points with those of the lost segments' chains to the root (the chain must be
        found for a segment to be labelled; the other points would only cost time), and take the labels of the
        segments the tracker has no pose for, where it left both the marker and its point free."""
        self._since_try = 0
        points = labelled.markers.points_mm
        lost = [s for s, t in zip(self.tracker.segments, tracked) if not t]
        chain = set(lost)                               # the lost segments and their chains to the pelvis
        for s in lost:
            while s in self.identifier.parents:
                s = self.identifier.parents[s]
                chain.add(s)
        held = [self.markerset.index(m) for s in chain for m in self.subject.segments[s].markers_mm]
        near = np.ones(len(points), bool)               # the free points, and those of the chains' markers
        near[labelled.point[labelled.point >= 0]] = False
        near[labelled.point[held][labelled.point[held] >= 0]] = True
        found = self.identifier.process(np.where(near[:, None], points, np.nan))
        mine = np.zeros(len(found.point), bool)
        for s in lost:
            if s in found.segments:
                mine[[self.markerset.index(m) for m in self.subject.segments[s].markers_mm]] = True
        busy = np.zeros(len(points), bool)
        busy[labelled.point[labelled.point >= 0]] = True
        take = mine & (found.point >= 0) & (labelled.point < 0)
        take[take] = ~busy[found.point[take]]
        if not take.any():
            return labelled
        point = np.where(take, found.point, labelled.point)
        positions = np.where(take[:, None], points[np.maximum(found.point, 0)], labelled.positions_mm)
        self.tracker.adopt(np.where(take[:, None], positions, np.nan))
        found_again = [s for s in lost if s in found.segments and take[[self.markerset.index(m) for m in
                                                                         self.subject.segments[s].markers_mm]].any()]
        self.segments_reacquired += len(found_again)
        log.debug("segments %s identified again (%d markers)", ", ".join(found_again), take.sum())
        free = np.ones(len(points), bool)
        free[point[point >= 0]] = False
        return dataclasses.replace(labelled, positions_mm=positions, point=point,
                                   reidentified=labelled.reidentified | take, unlabelled=np.flatnonzero(free),
                                   confidence=self.tracker.confidence(positions)).with_source("reacquired", take)

    def _identify(self, labelled: LabelledMarkers) -> LabelledMarkers:
        """Identify the frame's points from nothing; take the result when it finds :data:`MIN_SEGMENTS` segments
        and more labels than the tracker has, and track on from it."""
        points = labelled.markers.points_mm
        self._since_try = 0
        found = self.identifier.process(points)
        self.last_identification = found
        if len(found.segments) < MIN_SEGMENTS or (found.point >= 0).sum() <= (labelled.point >= 0).sum():
            return labelled
        positions = found.positions(points)
        self.tracker.restart(positions)
        again = self.identified
        self.acquisitions += 1
        self.reacquisitions += again
        self.source = "subject"
        log.info("subject identified from its own geometry (%d of %d markers, segments %s)%s",
                 (found.point >= 0).sum(), len(found.point), ", ".join(found.segments),
                 f"; in doubt: {', '.join(found.in_doubt)}" if found.in_doubt else "")
        free = np.ones(len(points), bool)
        free[found.point[found.point >= 0]] = False
        return LabelledMarkers(labelled.names, positions, found.point, found.point >= 0, np.flatnonzero(free),
                               labelled.markers, sources(found.point, "reacquired" if again else "subject"),
                               labelled.segments, self.tracker.confidence(positions))

    def label_static(self, frame_sets: Sequence[Sequence]) -> np.ndarray:
        """Label the static pose without help (:mod:`.labelling`) and track it through ``frame_sets``; returns the
        labelled markers (F, M, 3) mm (also :attr:`static_positions`), and tracking goes on from the last of them,
        with the subject's geometry when there is one. CalibrationError when the pose cannot be labelled
        unambiguously (naming the markers in doubt)."""
        candidates = [self.reconstructor.process(fs) for fs in frame_sets[:LABEL_FROM_FRAMES]]
        first = max(candidates, key=len)
        labels = self.labeller.process(first.points_mm)
        labels.check()
        self.static_labels = labels
        guess = np.where((labels.point >= 0)[:, None], labels.positions(first.points_mm), labels.expected_mm)
        self.tracker = Tracker(self.markerset, None, self.tracker.settings)
        self.tracker.start(guess)
        positions = np.stack([self.process(fs).positions_mm for fs in frame_sets])
        self.static_positions = positions
        self._go_on(positions)
        return positions

    def calibrate_static(self, frame_sets: Sequence[Sequence], *, static: str = "") -> Subject:
        """:meth:`label_static`, then calibrate the subject from the labelled frames
        (:func:`mocapd.daemon.model.subject.calibrate`) and track with it. CalibrationError when the pose cannot be
        labelled or the calibration fails."""
        self.subject = None
        positions = self.label_static(frame_sets)
        self.subject = calibrate(self.markerset, positions, static=static)
        self.identifier = SubjectIdentifier(self.markerset, self.subject)
        self._go_on(positions)
        seen = np.isfinite(positions).all(axis=2)
        log.info("static calibration: %d frames, %d of %d markers labelled", len(positions), seen.any(axis=0).sum(),
                 len(self.markerset.names))
        return self.subject

    def _go_on(self, positions: np.ndarray) -> None:
        """Track on from each marker's last labelled place in ``positions`` (F, M, 3), with the subject's
        geometry when there is one."""
        seen = np.isfinite(positions).all(axis=2)
        last = np.where(seen.any(axis=0)[:, None], positions[np.argmax(np.cumsum(seen, axis=0), axis=0),
                                                             np.arange(positions.shape[1])], np.nan)
        self.tracker.start(last, self.subject)
        self.source = self._new_source = "static"
