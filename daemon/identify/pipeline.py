"""Centroids → labelled 3-D markers: the correspondence and identification stages wired together, the same for the
live daemon and the offline ``mocapd reconstruct`` command.

The tracker's predictions for a frame go to the correspondence stage with that frame's centroids, which is how a
prediction resolves what two cameras alone cannot (:mod:`mocapd.daemon.reconstruct.correspond`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from ..calibration.calfile import Calibration
from ..config import CorrespondConfig, LabellingConfig, TrackingConfig
from ..model.markerset import MarkerSet
from ..model.subject import Subject, calibrate
from ..reconstruct.correspond import Reconstructor
from .labelling import StaticLabeller, StaticLabels
from .tracking import LabelledMarkers, Tracker

log = logging.getLogger(__name__)

LABEL_FROM_FRAMES = 10
"""The static pose is labelled in the frame with the most points among its first frames, this many."""


class MarkerPipeline:
    """``process(centroids) -> LabelledMarkers`` for one frame set (per camera, a
    :class:`~mocapd.daemon.detect.Centroids` or its ``uv_px``, in the calibration's camera order).

    Start it with a subject (an earlier static calibration), or with :meth:`calibrate_static` on the frame sets of a
    static trial."""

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

    def process(self, centroids: Sequence) -> LabelledMarkers:
        tracker = self.tracker
        return tracker.process(self.reconstructor.process(centroids, tracker.prediction, tracker.prediction_gate_mm))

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
