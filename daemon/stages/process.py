"""The processing stage: one :class:`~mocapd.daemon.stages.assemble.FrameSet` → labelled 3-D markers, segment poses and
joint angles (DESIGN.md: reconstructor → identifier → segment model). A plain object: the runtime runs it in a process
of its own (:mod:`.process_worker`), live and in a replay, with the same results for the same frame sets.

Until a subject is calibrated (or loaded) the markers are reconstructed and tracked but not labelled, and there are
no poses: :attr:`Result.kinematics` is None. A loaded subject is identified in whatever posture it is in.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

from mocapd.daemon.core import worker
from mocapd.daemon.core.config import CorrespondConfig, LabellingConfig, TrackingConfig
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.identify.background import InProcess, InWorker
from mocapd.daemon.stages.identify.pipeline import MarkerPipeline
from mocapd.daemon.stages.identify.tracking import LabelledMarkers
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.pose import Kinematics, SegmentModel
from mocapd.daemon.stages.model.subject import Subject

from .assemble import FrameSet

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class Result:
    """What one frame set became. ``kinematics`` has one row (the live frame), None without a subject."""

    frame_set: FrameSet
    labelled: LabelledMarkers
    kinematics: Kinematics | None


@dataclasses.dataclass(frozen=True)
class IdentificationStatus:
    """How the subject is identified (the processing stage's; counted since its labels were last set up: a static
    capture, a subject loaded): whether its labels are held now (``identified``: identified, and a segment of it
    tracked in the last frame set), how they were obtained at first (``source``: ``static``, ``subject`` or
    ``template``; None before), the identifications from nothing (``acquisitions``), those of them after the subject
    had been identified (``reacquisitions``: after a loss), lost segments found again while others were tracked
    (``segments_reacquired``), the markers the last identification left in doubt (``in_doubt``), the
    tracker's swap check (``swaps_detected`` = ``swaps_corrected`` + ``swaps_dropped``), and the answers of the
    identification worker that came after their frame set (``late_answers``, the worker slower than its delay,
    :mod:`.identify.background`; not waited for) and the most frame sets one came after it (``longest_late``)."""

    identified: bool = False
    source: str | None = None
    acquisitions: int = 0
    reacquisitions: int = 0
    segments_reacquired: int = 0
    in_doubt: tuple[str, ...] = ()
    swaps_detected: int = 0
    swaps_corrected: int = 0
    swaps_dropped: int = 0
    late_answers: int = 0
    longest_late: int = 0


class Processor:
    """``process(frame_set) -> Result``. ``calibration`` must list the cameras in the frame sets' order;
    ``min_markers`` is the tracking markers a segment needs in a frame (``model.min_tracking_markers``);
    ``correspond``, ``labelling`` and ``tracking`` set the stages of :class:`~.identify.pipeline.MarkerPipeline`
    (the config's sections of those names).

    Markers are labelled once the static pose has been (:meth:`start`), or, with a subject, once the subject has
    been identified in any posture from its own geometry (:mod:`.identify.acquire`, in the frame sets as they come);
    until then they are tracked unlabelled. With ``identify_in_worker`` that identification runs in a worker process
    (:mod:`.identify.background`: the live daemon, whose frame sets do not wait for it; :meth:`close` stops it);
    without, in the frame set that asks for it (the same labels for the same frame sets, every time). With
    ``recorded`` (a replay), in the frame set that asks for it too, but its answer taken in the frame set the
    recording says (``process``'s ``identification_age``, :class:`~.identify.pipeline.MarkerPipeline`): the labels of
    the live run, whichever way it identified."""

    def __init__(
        self,
        calibration: Calibration,
        markerset: MarkerSet,
        *,
        subject: Subject | None = None,
        min_markers: int = 3,
        correspond: CorrespondConfig = CorrespondConfig(),
        labelling: LabellingConfig = LabellingConfig(),
        tracking: TrackingConfig = TrackingConfig(),
        identify_in_worker: bool = False,
        template: bool = False,
        recorded: bool = False,
    ):
        self.identify_in_worker = identify_in_worker and not recorded
        self.recorded = recorded
        self.template = template
        """Without a subject, identify it from the marker set's template and calibrate it from its walking
        (``model.template``, :mod:`.identify.template`)."""
        self._identification_worker: InWorker | None = None
        """The worker that identifies the subject when :attr:`identify_in_worker` (one for every pipeline the
        processor makes), started here and waited for: it is ready before the first frame set (a worker that became
        ready in the middle of the frame sets would make their labels depend on when)."""
        if self.identify_in_worker:
            self._identification_worker = self._started(markerset, subject)
        self.calibration = calibration
        self.markerset = markerset
        self.min_markers = min_markers
        self.stages = {"correspond": correspond, "labelling": labelling, "tracking": tracking}
        """The settings of the pipeline's stages, as :class:`~.identify.pipeline.MarkerPipeline` takes them."""
        self.pipeline = self._pipeline(calibration, subject)
        self.model = self._model(subject)
        self.labelled = False
        """Whether the static pose has been labelled (so that there are labels to track)."""

    @property
    def subject(self) -> Subject | None:
        return self.pipeline.subject

    def _pipeline(self, calibration: Calibration, subject: Subject | None) -> MarkerPipeline:
        return MarkerPipeline(
            calibration,
            self.markerset,
            subject=subject,
            **self.stages,
            identifiers=self._worker if self.identify_in_worker else InProcess,
            template=self.template,
            recorded=self.recorded,
        )

    def _worker(self, markerset: MarkerSet, subject: Subject) -> InWorker:
        """The identification worker, told of ``subject`` (:mod:`.identify.background`; started again if it has
        gone)."""
        if self._identification_worker.process.poll() is not None:
            self._identification_worker.close()
            self._identification_worker = self._started(markerset, subject)
        self._identification_worker.use(subject)
        return self._identification_worker

    @staticmethod
    def _started(markerset: MarkerSet, subject: Subject | None) -> InWorker:
        """An identification worker for ``subject`` (None: none yet), ready."""
        identification = InWorker(markerset, subject)
        try:
            if not identification.ready():
                raise worker.WorkerLost(f"the identification worker did not start within {worker.START_TIMEOUT_S:g} s")
        except BaseException:
            identification.close()
            raise
        return identification

    def close(self) -> None:
        """Stop the identification worker, if there is one."""
        if self._identification_worker is not None:
            self._identification_worker.close()

    def _model(self, subject: Subject | None) -> SegmentModel | None:
        return None if subject is None else SegmentModel(self.markerset, subject, min_markers=self.min_markers)

    def process(self, frame_set: FrameSet, identification_age: int | None = None) -> Result:
        """What ``frame_set`` becomes; ``identification_age``: with ``recorded``, the recording's for it."""
        labelled = self.pipeline.process(frame_set.uv_px(), identification_age)
        self.labelled = self.labelled or self.pipeline.identified  # (a subject identified in any posture)
        kinematics = None if self.model is None else self.model.process(labelled.positions_mm[None])
        return Result(frame_set, labelled, kinematics)

    def predict(self) -> None:
        """Make the next frame set's predictions now (:meth:`~.identify.tracking.Tracker.predict`), between two
        frame sets: the worker does it once a set's messages are out, so that the next set's pose does not wait
        for it. Without this call :meth:`process` makes them when it needs them."""
        self.pipeline.tracker.predict()

    def start(self, frame_sets: Sequence[FrameSet], *, calibrate: bool, static: str = "") -> Subject:
        """Label the static pose in ``frame_sets`` (the subject standing still) without help and track on from it;
        with ``calibrate``, or without a subject, also calibrate the subject from them. CalibrationError (naming
        the markers in doubt) leaves the processor as it was. Without ``calibrate``, a subject already identified
        in its own posture (:mod:`.identify.acquire`) is kept as it is tracked: the frame sets are not labelled."""
        if not frame_sets:
            raise CalibrationError("static pose: no frame sets captured")
        if not calibrate and self.subject is not None and self.pipeline.acquisitions:
            # Identified in its own posture already: a "static" pose of a subject who is walking could only be
            # labelled wrong by the standing-pose labeller, and would replace right labels with it.
            log.info("static pose not labelled: the subject is identified from its own geometry already")
            return self.subject
        pipeline = self._pipeline(self.calibration, self.subject)
        uv = [fs.uv_px() for fs in frame_sets]
        if calibrate or self.subject is None:
            subject = pipeline.calibrate_static(uv, static=static)
        else:
            pipeline.label_static(uv)
            subject = self.subject
        self.pipeline, self.model, self.labelled = pipeline, self._model(subject), True
        return subject

    def identification(self) -> IdentificationStatus:
        """How the subject is identified (``status``'s ``identification``), since the pipeline was last made
        (:meth:`start`, :meth:`replace`)."""
        p = self.pipeline
        swaps = p.tracker.swaps
        doubt = p.last_identification.in_doubt if p.last_identification is not None else ()
        return IdentificationStatus(
            p.held,
            p.source,
            p.acquisitions,
            p.reacquisitions,
            p.segments_reacquired + p.tracker.reacquired,
            doubt,
            swaps.detected,
            swaps.corrected,
            swaps.dropped,
            p.late_answers,
            p.longest_late,
        )

    def unlabelled(self) -> tuple[str, ...]:
        """The markers without a label in the last frame set."""
        return tuple(n for n, age in zip(self.markerset.names, self.pipeline.tracker.age) if age > 0)

    def replace(self, *, calibration: Calibration | None = None, subject: Subject | None = None) -> None:
        """Go on with another calibration (same cameras, same order) and/or subject, keeping the labels."""
        calibration = calibration or self.calibration
        subject = subject or self.subject
        if calibration.ids != self.calibration.ids:
            raise CalibrationError(
                f"the new calibration's cameras ({', '.join(calibration.ids)}) are not the "
                f"running ones ({', '.join(self.calibration.ids)})"
            )
        model = self._model(subject)
        pipeline = self._pipeline(calibration, subject)
        if self.labelled:
            pipeline.tracker.start(self.pipeline.tracker.position, subject)
        self.pipeline, self.calibration, self.model = pipeline, calibration, model
