"""Centroids → labelled 3-D markers: the correspondence and identification stages wired together, the same for the
live daemon and the offline ``mocapd reconstruct`` command.

The tracker's predictions for a frame go to the correspondence stage with that frame's centroids, which is how a
prediction resolves what two cameras alone cannot (:mod:`mocapd.daemon.stages.reconstruct.correspond`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence

import numpy as np

from mocapd.daemon.core.config import CorrespondConfig, LabellingConfig, TrackingConfig
from mocapd.daemon.core.worker import WorkerLost
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject, calibrate
from mocapd.daemon.stages.reconstruct.correspond import Markers3D, Reconstructor

from .acquire import Identification, SubjectIdentifier
from .background import Answer, Ask, Identifiers, InProcess
from .labelling import StaticLabeller, StaticLabels
from .template import SelfCalibration
from .tracking import LabelledMarkers, Tracker, sources

log = logging.getLogger(__name__)

LABEL_FROM_FRAMES = 10
"""The static pose is labelled in the frame with the most points among its first frames, this many."""
LOST_FRACTION = 0.5
"""With a subject, a frame set in which fewer than this fraction of its segments are tracked is identified from
nothing (:mod:`.acquire`): at start, when the subject walks in, after a loss."""
MIN_SEGMENTS = 2
"""An identification is taken when it finds at least this many segments, its labels give the tracker a pose of all
the subject's but :data:`UNPOSED_SEGMENTS`, and more labels than the tracker has."""
UNPOSED_SEGMENTS = 1
"""... all but this many (a segment the tracker poses by its neighbours' joints counts as posed,
:meth:`.tracking.Tracker._by_joints`): a segment the tracker cannot pose is labelled by its markers' own motion,
and one whose markers are not in the identification's points (3+ cameras) waits for the next identification of the
segments lost (:data:`RETRY_FRAMES`; the next question, after the whole subject is taken): taken with the subject
half in view, the CAST walk-in's labels were 97.6 % of those visible from then (99.7 % taken with one segment left
out; walk1's walk-in was re-acquired each time its labels grew)."""
RETRY_FRAMES = 5
"""While the subject is tracked but some of its segments are not, they are identified every this many frame sets
(their labels taken where the tracker has left the points free)."""
FROM_NOTHING_CAMERAS = 3
"""With a subject's own geometry, the subject is identified from nothing among the points this many cameras or more
see: two cameras place a point along their rays only as well as the angle between them allows (walk2's LTH2, seen
by two cameras 2.8 m out of the middle, was 12 mm off, within the subject's tolerances, and wrong); the tracker then
labels the points of two cameras by the segments' poses. From the template (tolerances of centimetres, labels
published once identifications in other postures agree), from all points: it needs them to see every marker the
subject is calibrated from."""
ANSWER_WAIT_S = 5.0
"""An identifier that has not answered this long after the answer's frame set is taken for gone."""
RECORDED_WAIT_FRAMES = 200
"""With ``recorded`` (:class:`MarkerPipeline`): a question out this many frame sets with no answer recorded for it
means that the replay is not in step with the recording (one started in the middle of a run, whose pipeline was
tracking before): its answers are taken at once from then on. (Live, the identification worker has answered 19
frame sets late at most: 97 ms at 200 Hz.)"""
CATCH_UP_FRAMES = 4
"""Of the frame sets tracked since a question, at most this many are tracked again in one frame set once its answer
is taken: as many as an answer in time needs (its identifier's ``delay_frames`` less one, :mod:`.background`), so
that a late answer's longer backlog is caught up over the next frame sets, a few at a time, and never holds one
frame set up."""


@dataclasses.dataclass(eq=False)
class _Question:
    """An identification asked for frame ``tag`` (:meth:`MarkerPipeline._ask`): the tracker as it was after that frame
    (``tracker``, a copy) and the frame's labels (``labelled``), which segments were lost (``lost``; None: the whole
    subject), and the 3-D points of the frames tracked since (``since``), to track again once the answer comes.
    Once it has come: the markers it labelled and how (``taken``), and how many of ``since`` are tracked again
    (``caught``); until then, when it was first due (``due_s``, monotonic s)."""

    tag: int
    tracker: Tracker
    labelled: LabelledMarkers
    lost: list[str] | None
    since: list[Markers3D] = dataclasses.field(default_factory=list)
    taken: tuple[np.ndarray, str] | None = None
    caught: int = 0
    due_s: float | None = None


class MarkerPipeline:
    """``process(centroids) -> LabelledMarkers`` for one frame set (per camera, a
    :class:`~mocapd.daemon.stages.detect.Centroids` or its ``uv_px``, in the calibration's camera order).

    Start it with a subject (an earlier static calibration), or with :meth:`calibrate_static` on the frame sets of a
    static trial. With a subject, a frame set in which the subject is not tracked (:data:`LOST_FRACTION`) is
    identified from the subject's own geometry in any posture (:class:`.acquire.SubjectIdentifier`), and tracking
    goes on from there: no standing start is needed.

    The identification is asked of ``identifiers(markerset, subject)`` (:mod:`.background`; default:
    :class:`.background.InProcess`, which answers at once: each frame set is labelled as if it waited for it). An
    identifier in a worker process answers its ``delay_frames`` frame sets later, while these go on being tracked:
    the answer is then taken in the frame it was asked for, and the frame sets since are tracked again from there
    (:data:`CATCH_UP_FRAMES` of them in a frame set at most). A slower identifier is not waited for: the frame sets
    go on being tracked until its answer comes, and each one late is counted (:attr:`late_answers`). The next
    question waits as many frame sets again. Each frame set's labels say how many frame sets after its question an
    answer taken in it came (``identification_age``): the labels depend on it, not on the frame sets alone, and a
    recording keeps it. With ``recorded``, the frame sets are a recording's, and each answer is taken in the frame
    set whose recorded ``identification_age`` (:meth:`process`) says so (the identifier must have it then: an
    :class:`~.background.InProcess`), so that a replay labels as the live run did however fast each identifier was.

    Without a subject, with ``template``: the subject is identified from the marker set's template, tracked, and
    calibrated from its own walking, then identified and tracked with its own geometry (:mod:`.template`;
    :attr:`template` holds the state)."""

    def __init__(
        self,
        calibration: Calibration,
        markerset: MarkerSet,
        *,
        subject: Subject | None = None,
        correspond: CorrespondConfig = CorrespondConfig(),
        labelling: LabellingConfig = LabellingConfig(),
        tracking: TrackingConfig = TrackingConfig(),
        identifiers: Callable[[MarkerSet, Subject], Identifiers] = InProcess,
        template: bool = False,
        recorded: bool = False,
    ):
        self.markerset = markerset
        self.recorded = recorded
        self.reconstructor = Reconstructor(calibration, correspond)
        self.labeller = StaticLabeller(markerset, labelling)
        self.tracker = Tracker(markerset, subject, tracking)
        self.subject = subject
        self.static_labels: StaticLabels | None = None
        """The labels of the static pose, after :meth:`calibrate_static` ..."""
        self.static_positions = np.zeros((0, len(markerset.names), 3))
        """... and the labelled markers (F, M, 3) mm of its frames."""
        self.acquisitions = 0
        """How many times the subject was identified from nothing (:attr:`identifier`) ..."""
        self.reacquisitions = 0
        """... of them after it had been identified (after a loss) ..."""
        self.segments_reacquired = 0
        """... and how many times a segment lost while others were tracked was identified again."""
        self.late_answers = 0
        """How many answers came after their frame set (an identifier slower than its ``delay_frames``) ..."""
        self.longest_late = 0
        """... and the most frame sets one came after it."""
        self.source: str | None = None
        """How the labels tracked were obtained at first: ``static`` (:meth:`label_static`), ``subject`` (from the
        subject's geometry), ``template`` (from the marker set's template, :attr:`template`) or ``self-calibrated``
        (from the subject's geometry calibrated from its walking, then); None before."""
        self.last_identification: Identification | None = None
        self._since_try = 0
        self._frame = 0
        self._question: _Question | None = None
        self._rest = 0
        """Frame sets to go before the next question: as many as were tracked while the last one was out (its
        identifier's ``delay_frames`` less one), so that a worker identifies at most half the time (and leaves the
        rest of its core to the others)."""
        self._age: int | None = None
        """The ``identification_age`` of the frame set being processed: of the answer taken in it (None: none) ..."""
        self._recorded_age: int | None = None
        """... and, with ``recorded``, the recording's for it."""
        self._new_source: str | None = None
        """The source of the labels the next frame set carries over from outside it (``static``)."""
        self._identifiers = identifiers
        self.identifiers: Identifiers | None = None
        """Who identifies the subject (:mod:`.background`), once there is one."""
        self.identifier: SubjectIdentifier | None = None
        self._use(subject)
        self.template: SelfCalibration | None = None
        """With ``template`` and no subject: the template identification and self-calibration, whose ``source``,
        ``frames`` and ``waiting_for`` say where the subject's geometry comes from."""
        if template and subject is None:
            self.template = SelfCalibration(markerset)
            self.tracker = Tracker(markerset, self.template.subject, tracking)
            self.identifier, self.identifiers = self.template.identifiers.identifier, self.template.identifiers

    def _use(self, subject: Subject | None) -> None:
        """Identify ``subject`` from now on (the joint tree of :attr:`identifier`, the questions to
        :attr:`identifiers`)."""
        if subject is None:
            return
        self.identifier = SubjectIdentifier(self.markerset, subject)
        if self.identifiers is None:
            self.identifiers = self._identifiers(self.markerset, subject)
        else:
            self.identifiers.use(subject)
        self._question = None

    @property
    def identified(self) -> bool:
        """Whether there are labels to track: the static pose labelled, or the subject identified."""
        return self.static_labels is not None or self.acquisitions > 0

    @property
    def held(self) -> bool:
        """Whether the subject's labels are held now: identified (:attr:`identified`), and with a subject, a segment
        of it tracked in the last frame set."""
        return self.identified and (self.subject is None or bool(self.tracker.tracked.any()))

    def process(self, centroids: Sequence, identification_age: int | None = None) -> LabelledMarkers:
        """The labels of one frame set; with ``recorded``, ``identification_age`` is what the recording's labels of
        it said (:class:`MarkerPipeline`), and ignored otherwise."""
        self._recorded_age, self._age = identification_age, None
        if self.template is None or self.template.settled(self._frame):
            labelled = self._process(centroids)
        else:
            labelled = self._from_template(centroids)
        if self.recorded and self._age != identification_age:
            self._out_of_step(
                f"the recording's answer was {identification_age} frame sets after its question, this replay's "
                f"{self._age}"
            )
        return labelled if self._age is None else dataclasses.replace(labelled, identification_age=self._age)

    def _out_of_step(self, why: str) -> None:
        """The replay's labels are not the recording's (``why``): identify at once from now on."""
        log.warning(
            "replay, frame set %d: %s; it is not in step with the recording (one started in the middle of a run?): "
            "its identifications are taken at once from now on",
            self._frame,
            why,
        )
        self.recorded = False

    def _process(self, centroids: Sequence) -> LabelledMarkers:
        self._frame += 1
        markers = self.reconstructor.process(centroids, self.tracker.prediction, self.tracker.prediction_gate_mm)
        try:
            taken = self._answered()
        except WorkerLost as e:  # (its question is forgotten: asked again in process)
            self._in_process(e)
            taken = None
        if taken is not None:  # found with the predictions of the tracker replaced
            markers = _unhinted(markers)
        labelled = self.tracker.process(markers)
        if taken is not None:
            where, source = taken
            where = where & (labelled.point >= 0)
            labelled = dataclasses.replace(labelled, reidentified=labelled.reidentified | where).with_source(
                source, where
            )
        if self._new_source is not None:
            labelled = labelled.with_source(self._new_source, labelled.source == "tracked")
            self._new_source = None
        if self._question is not None:
            self._question.since.append(markers)
            return labelled
        try:
            if self.identifier is None or len(markers) < 3 or self.identifiers.busy:  # (busy: a worker starting)
                return labelled
        except WorkerLost as e:
            self._in_process(e)
        if self._rest:
            self._rest -= 1
            return labelled
        tracked = self.tracker.tracked
        self._since_try += 1
        if tracked.sum() < LOST_FRACTION * len(tracked):
            return self._ask(labelled, None)
        if not tracked.all() and self._since_try >= RETRY_FRAMES:
            return self._ask(labelled, [s for s, t in zip(self.tracker.segments, tracked) if not t])
        return labelled

    def _ask(self, labelled: LabelledMarkers, lost: list[str] | None) -> LabelledMarkers:
        """Ask for this frame's identification: of every point (``lost`` None; with a subject, those
        :data:`FROM_NOTHING_CAMERAS` see), or of the free points and those of the ``lost`` segments' chains to the
        root (the chain must be found for a segment to be labelled; the other points would only cost time). The
        frame's labels: with the answer, when it is taken at once. The lost segments' children are asked with
        them: the points of a neighbour left out are others' to fit (the thighs fitted three of the pelvis's four
        points, cadop walking in, and no pelvis beat a pelvis not found beside them); and the root's children, whose
        hip centres pose a pelvis seen by its two ASIS (without the right thigh's points, cadop's left foot, lost
        walking in, was not found again for 0.9 s: no pelvis, so no chain to it)."""
        self._since_try = 0
        points = labelled.markers.points_mm
        if lost is None and self.subject is not None:
            points = np.where((labelled.markers.n_cameras >= FROM_NOTHING_CAMERAS)[:, None], points, np.nan)
        if lost is not None:  # the lost segments, their children and their chains to the pelvis
            parents = self.identifier.parents
            chain = set(lost) | {c for c, p in parents.items() if p in lost}
            for s in lost:
                while s in parents:
                    s = parents[s]
                    chain.add(s)
            chain |= {c for c, p in parents.items() if p not in parents}  # the root's children: its joints
            held = [self.markerset.index(m) for s in chain for m in self.identifier.subject.segments[s].markers_mm]
            near = np.ones(len(points), bool)  # the free points, and those of the chains' markers
            near[labelled.point[labelled.point >= 0]] = False
            near[labelled.point[held][labelled.point[held] >= 0]] = True
            points = np.where(near[:, None], points, np.nan)
        try:
            self.identifiers.ask(Ask(self._frame, points))
        except WorkerLost as e:
            self._in_process(e).ask(Ask(self._frame, points))
        question = _Question(self._frame, self.tracker, labelled, lost)
        at_once = self._recorded_age == 0 if self.recorded else not self.identifiers.delay_frames
        if at_once and (answer := self.identifiers.answer()) is not None:
            self._age = 0
            return self._take(question, answer.found)[0]
        question.tracker = self.tracker.copy()  # as it is now, to take the answer in when it comes
        self._question = question
        return labelled

    def _answered(self) -> tuple[np.ndarray, str] | None:
        """Take the answer to the question out in the frame set :meth:`_received` gives it (never waited for): in the
        frame it was asked for, on the tracker as it was then, which then tracks the frames since again,
        :data:`CATCH_UP_FRAMES` a frame set, and replaces :attr:`tracker` once it has caught up. The markers
        labelled by the answer (M,) bool and how (their ``source``) in the frame set that replaces it; None
        otherwise."""
        question = self._question
        if question is None:
            return None
        if question.taken is None:
            answer = self._received(question)
            if answer is None:
                return None
            self._age = self._frame - question.tag
            if answer.tag != question.tag:  # (not asked by this pipeline: dropped)
                log.warning("identification: the answer to frame %s came for frame %d", answer.tag, question.tag)
                return self._done(question)
            _, taken, source = self._take(question, answer.found)
            if not taken.any():
                return self._done(question)
            question.taken = taken, source
        for markers in question.since[question.caught : question.caught + CATCH_UP_FRAMES]:
            question.tracker.process(_unhinted(markers))
        question.caught = min(question.caught + CATCH_UP_FRAMES, len(question.since))
        if question.caught < len(question.since):
            return None
        self.tracker = question.tracker
        self._done(question)
        return question.taken

    def _received(self, question: _Question) -> Answer | None:
        """The answer to ``question`` when it is taken in this frame set: live, once it has come,
        :attr:`~.background.Identifiers.delay_frames` after the question or later (counted late; WorkerLost when
        none comes in :data:`ANSWER_WAIT_S` from when it was due); ``recorded``, where the recording took it (out of
        step after :data:`RECORDED_WAIT_FRAMES` without: at once)."""
        age = self._frame - question.tag
        if self.recorded:
            if age == self._recorded_age:
                return self.identifiers.answer()
            if age < RECORDED_WAIT_FRAMES:
                return None
            self._out_of_step(f"no answer was recorded {age} frame sets after its question")
        if age < self.identifiers.delay_frames:
            return None
        answer = self.identifiers.answer()
        if answer is None:  # late: tracked on, looked for again in the next frame set
            question.due_s = time.monotonic() if question.due_s is None else question.due_s
            if time.monotonic() - question.due_s > ANSWER_WAIT_S:
                raise WorkerLost(f"the identifier did not answer within {ANSWER_WAIT_S:g} s")
            return None
        late = age - self.identifiers.delay_frames
        self.late_answers += late > 0
        self.longest_late = max(self.longest_late, late)
        return answer

    def _done(self, question: _Question) -> None:
        """No question out from now on; the next one after as many frame sets as this one took."""
        self._question = None
        self._rest = len(question.since)

    def _in_process(self, lost: WorkerLost) -> InProcess:
        """The identification worker has gone (``lost``): identify in this process from now on (the question out,
        if any, is forgotten); the identifier."""
        log.error("%s; the subject is identified in the processing stage itself from now on", lost)
        self.identifiers, self._question = InProcess(self.markerset, self.subject), None
        return self.identifiers

    def _take(self, question: _Question, found: Identification) -> tuple[LabelledMarkers, np.ndarray, str]:
        """Take ``found`` (the answer to ``question``) into the question's tracker (as it was after that frame): the
        frame's labels, which markers the answer labelled (M,) bool (none when it was not taken), and how they were
        obtained (their ``source``).

        The whole subject: taken when it finds :data:`MIN_SEGMENTS` segments (and gives a pose of all but
        :data:`UNPOSED_SEGMENTS` of the subject's) and more labels than the tracker had,
        and tracked on from. Lost segments: the labels of the segments the tracker had no pose for, where it left
        both the marker and its point free."""
        labelled = question.labelled
        points = labelled.markers.points_mm
        none = np.zeros(len(found.point), bool)
        if question.lost is None:
            self.last_identification = found
            positions = found.positions(points)
            posed = question.tracker.posed(positions).sum()
            few = len(found.segments) < MIN_SEGMENTS or posed < len(question.tracker.segments) - UNPOSED_SEGMENTS
            if few or (found.point >= 0).sum() <= (labelled.point >= 0).sum():
                return labelled, none, ""
            question.tracker.restart(positions)
            source = "reacquired" if self.identified else "subject"
            self.acquisitions += 1
            self.reacquisitions += source == "reacquired"
            self._since_try = RETRY_FRAMES  # (its segments left out: asked for at the next question)
            self.source = "template" if self.template is not None and self.subject is None else "subject"
            log.info(
                "subject identified from its own geometry (%d of %d markers, segments %s)%s",
                (found.point >= 0).sum(),
                len(found.point),
                ", ".join(found.segments),
                f"; in doubt: {', '.join(found.in_doubt)}" if found.in_doubt else "",
            )
            free = np.ones(len(points), bool)
            free[found.point[found.point >= 0]] = False
            return (
                LabelledMarkers(
                    labelled.names,
                    positions,
                    found.point,
                    found.point >= 0,
                    np.flatnonzero(free),
                    labelled.markers,
                    sources(found.point, source),
                    labelled.segments,
                    question.tracker.confidence(positions),
                ),
                found.point >= 0,
                source,
            )
        mine = np.zeros(len(found.point), bool)
        for s in question.lost:
            if s in found.segments:
                mine[[self.markerset.index(m) for m in self.identifier.subject.segments[s].markers_mm]] = True
        busy = np.zeros(len(points), bool)
        busy[labelled.point[labelled.point >= 0]] = True
        take = mine & (found.point >= 0) & (labelled.point < 0)
        take[take] = ~busy[found.point[take]]
        if not take.any():
            return labelled, none, ""
        point = np.where(take, found.point, labelled.point)
        positions = np.where(take[:, None], points[np.maximum(found.point, 0)], labelled.positions_mm)
        question.tracker.adopt(np.where(take[:, None], positions, np.nan))
        found_again = [
            s
            for s in question.lost
            if s in found.segments
            and take[[self.markerset.index(m) for m in self.identifier.subject.segments[s].markers_mm]].any()
        ]
        self.segments_reacquired += len(found_again)
        log.debug("segments %s identified again (%d markers)", ", ".join(found_again), take.sum())
        free = np.ones(len(points), bool)
        free[point[point >= 0]] = False
        return (
            dataclasses.replace(
                labelled,
                positions_mm=positions,
                point=point,
                reidentified=labelled.reidentified | take,
                unlabelled=np.flatnonzero(free),
                confidence=question.tracker.confidence(positions),
            ).with_source("reacquired", take),
            take,
            "reacquired",
        )

    def _from_template(self, centroids: Sequence) -> LabelledMarkers:
        """:meth:`process` while the subject's geometry comes from the template (:mod:`.template`), and for a few
        frame sets after it is calibrated."""
        self._calibrate_self()
        labelled = self._process(centroids)
        if self.subject is not None:  # just calibrated: a segment the new start lost (no velocity yet)
            lost = [s for s, t in zip(self.tracker.segments, self.tracker.tracked) if not t]
            if not lost:  # is found again at once, from all the points
                return labelled
            return self._take(
                _Question(self._frame, self.tracker, labelled, lost),
                self.identifier.process(labelled.markers.points_mm),
            )[0]
        checked = self.template.check(self._frame, labelled)
        if checked is not None:  # identified from the template again: start from it, or take
            found, again = checked  # the markers the tracker had not labelled
            if again:
                self.tracker.restart(found)
            else:
                self.tracker.adopt(found)
        return self.template.published(labelled)  # from the template: the confirmed labels only

    def _calibrate_self(self) -> None:
        """Give the last frame set's labels to the self-calibration (:mod:`.template`); track with the geometry it
        gives (the template's, grown by the markers seen so far), and once it has calibrated the subject, track and
        identify with the subject's own, the labels kept."""
        seen = self.tracker.age == 0
        positions = np.where(seen[:, None], self.tracker.position, np.nan)
        subject = self.template.add(self._frame, positions, self.acquisitions)
        if subject is None:
            return
        if self.template.source == "self-calibrated":
            self.subject, self.identifiers, self.source = subject, None, "self-calibrated"
            self._use(subject)
        self.tracker.start(positions, subject)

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
        (:func:`mocapd.daemon.stages.model.subject.calibrate`) and track with it. CalibrationError when the pose cannot
        be labelled or the calibration fails."""
        self.subject = None
        if self.template is not None:  # a static trial: its subject's geometry, not the template's
            self.template = self.identifier = self.identifiers = None
        positions = self.label_static(frame_sets)
        self.subject = calibrate(self.markerset, positions, static=static)
        self._use(self.subject)
        self._go_on(positions)
        seen = np.isfinite(positions).all(axis=2)
        log.info(
            "static calibration: %d frames, %d of %d markers labelled",
            len(positions),
            seen.any(axis=0).sum(),
            len(self.markerset.names),
        )
        return self.subject

    def _go_on(self, positions: np.ndarray) -> None:
        """Track on from each marker's last labelled place in ``positions`` (F, M, 3), with the subject's
        geometry when there is one."""
        seen = np.isfinite(positions).all(axis=2)
        last = np.where(
            seen.any(axis=0)[:, None],
            positions[np.argmax(np.cumsum(seen, axis=0), axis=0), np.arange(positions.shape[1])],
            np.nan,
        )
        self.tracker.start(last, self.subject)
        self.source = self._new_source = "static"


def _unhinted(markers: Markers3D) -> Markers3D:
    """``markers`` as if found without predictions: those that found them were another tracker's, whose rows mean
    nothing to the one that takes the points now."""
    return dataclasses.replace(markers, predicted=np.full(len(markers), -1))
