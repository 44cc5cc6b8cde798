"""Without a subject file: identification from the marker set's template, then the subject calibrated from its own
walking (issue 22, "two sources of geometry", the second).

**The template subject.** :func:`.atlas.template` places the marker set's markers on a reference subject standing
in the standard pose (round anthropometric values for a 1.75 m adult; a rigid cluster at its ``position_mm`` in
the LCS of the segment it tracks). Calibrated as a static trial (:func:`mocapd.daemon.stages.model.subject.calibrate`),
that pose is a :class:`~mocapd.daemon.stages.model.subject.Subject` whose segments' marker geometry is the template's,
which :class:`.acquire.SubjectIdentifier` can identify in any posture. A real subject differs from it two ways:

- **Size.** Adults stand 1.50-1.95 m, 0.86-1.11 of the reference, and a segment's distances scale with it. The
  template is scaled to the points (:func:`scale_of`: the height of the three highest points, the pelvis's,
  against the template's, as the static labelling does, within :data:`SCALES`). A rigid cluster's shape is not
  scaled (the plate is the plate), only its place, which moves with the joint its segment's origin is.
- **Proportions.** Scaled, each landmark is still off by its :data:`.atlas.LANDMARKS_MM` spread between people
  (25 mm for the bony landmarks; the template is "good to a few centimetres"), and a cluster's place on its
  segment by :data:`.atlas.CLUSTER_SIGMA_MM` (30 mm). A distance between two landmarks is then off by about
  √2 · 25 ≈ 35 mm at one σ: :data:`TOL_MM`, 40 mm, the gate on distances and on a marker's place, takes that in.
  Once three markers fix a segment, its refit on all of them leaves each about 10 mm from its place (the
  landmarks' spread shared out over a segment's 4-10 markers, plus skin motion in walking): :data:`SIGMA_MM`, the
  unit of the fit costs. A joint centre of the template (Bell's hip centre, the epicondyles' and malleoli's
  midpoints) is off by two landmarks' errors and the segment's refit: :data:`JOINT_MM`, 40 mm.

Three more tests keep the no-silent-swap rule with these wider tolerances, under which more wrong ways fit:

- a marker another way gives another point at nearly the same cost stays unlabelled, named in doubt, as with a
  subject file (:mod:`.acquire`; the 3 σ margin is 30 mm here);
- two neighbouring segments' ways go together only when the child is turned by at most :data:`MAX_TURN_DEG` from
  its standing orientation relative to the parent (:class:`TemplateIdentifier`): the joint gate (4 ×
  :data:`JOINT_MM`) lets a foot turned heel for toe put its ankle near the shank's, no joint turns a segment half
  round;
- a segment keeps its labels only with :data:`SUPPORTED_MARKERS` of them left after the doubt, and its chain to
  the root kept (:meth:`TemplateIdentifiers._supported`).

**Self-calibration** (:class:`SelfCalibration`, driven by :class:`.pipeline.MarkerPipeline` with ``template``).
Once identified from the template, the subject is tracked with the template's geometry, each marker's replaced by
where it is seen the first time its segment has a pose (:meth:`SelfCalibration._grown`: the template's places are
centimetres off, and the tracker's rigid check would drop every marker so far from them). The pipeline asks the
template identification again every few frame sets; a label is published only once identifications
:data:`CONFIRM_FRAMES` frame sets apart, in other postures, both agree with it (a wrong way fits by chance in one
posture, not in the next), and an identification that disagrees starts its confirmation again. As soon as
:data:`WINDOW_FRAMES` frame sets have every marker the segment model needs (:func:`needed`: each segment's landmarks
and tracking markers) confirmed and labelled in most of them (:data:`SEEN_FRACTION`), the subject is calibrated from
that window (:func:`mocapd.daemon.stages.model.subject.calibrate`), checked for rigidity (:data:`RIGID_MM`), and
tracking and identification go on with its own geometry, the labels kept.

The template identification is answered in process (:class:`TemplateIdentifiers`), and only until the subject is
calibrated.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import SegmentCalibration, Subject, calibrate

from . import atlas
from .acquire import Identification, SubjectIdentifier
from .background import Answer, Ask
from .tracking import LabelledMarkers, sources

log = logging.getLogger(__name__)

TOL_MM = 40.0
"""How far a real subject's inter-marker distances and marker places may be from the scaled template's (module
docstring: two landmarks' spread between people of one size)."""
SIGMA_MM = 10.0
"""The spread of a marker about its place on the template refitted to its segment."""
JOINT_MM = 40.0
"""The spread of a template joint centre about the subject's."""
SUPPORTED_MARKERS = 3
"""A segment found from the template keeps its labels only with this many left after the doubt (and its chain to
the root kept): fewer fix no pose of their own."""
ROOT_MARKERS = 4
"""... and the root (the pelvis) only when found with this many (some may be in doubt), or with two of its children
(both thighs) kept: three of its markers with one thigh joined fitted a walking-in subject's knee and shank markers
by chance, in frame after frame (the rendered CAST walk-in)."""
MAX_TURN_DEG = 120.0
"""Two neighbouring segments' ways go together only when the child is turned from its standing orientation relative
to the parent by at most this (:class:`TemplateIdentifier`): knee flexion reaches 70° in gait and 100° on stairs, a
segment fitted heel for toe or upside down is turned 150-180°."""
SCALES = (0.8, 1.25)
"""The template is scaled to the points within these (a 1.40-2.19 m adult)."""
SCALE_STEP = 0.025
"""Scales are rounded to this (the identifiers of each are kept)."""
WINDOW_FRAMES = 50
"""The frame sets a self-calibration is made from (0.5 s at 100 Hz)."""
SEEN_FRACTION = 0.5
"""In the window, each marker the segment model needs is labelled in at least this fraction of the frame sets,
and each segment's landmarks together in as many."""
CHECK_FRAMES = 5
"""While the subject is tracked from the template, every this many frame sets it is identified from the template
again, to confirm the labels."""
CONFIRM_FRAMES = 10
"""A label is confirmed when template identifications this many frame sets apart or more (other postures) both
agree with the tracker's label: a wrong way of a segment fits by chance, in one posture and not the next."""
RIGID_MM = 15.0
"""In the window, no marker may be further than this from its place by the calibrated subject's rigid fit of its
segment: skin moves by 5-10 mm over a step, a marker whose label changed hands moves by its distance to the other
(30 mm and more on a segment)."""


def needed(markerset: MarkerSet) -> tuple[str, ...]:
    """The markers the segment model needs, in marker-set order: each segment's landmarks and tracking markers."""
    want = {m for s in markerset.segments.values() for m in (*s.landmarks.values(), *s.tracking)}
    return tuple(n for n in markerset.names if n in want)


def template_subject(markerset: MarkerSet, scale: float = 1.0) -> Subject:
    """The template's reference subject (:func:`.atlas.template`), every landmark ``scale`` times as far from the
    floor below the mid-ASIS point, as a subject of ``markerset`` (its ``static``: "template"). ConfigError naming
    the markers the template cannot place that the segment model needs (:func:`needed`)."""
    places, _ = atlas.template(markerset)
    unplaced = [n for n, p in zip(markerset.names, places) if n in needed(markerset) and not np.isfinite(p).all()]
    if unplaced:
        raise ConfigError(
            f"marker set {markerset.name!r}: the template cannot place {', '.join(unplaced)}, which "
            f"the segment model needs: give each a position_mm on the segment it tracks, or a "
            f"landmark role or name (docs/markersets.md), or calibrate the subject from a static trial"
        )
    subject = calibrate(markerset, places[None], static="template")
    segments = {}
    for name, cal in subject.segments.items():
        cluster = {m for m in markerset.segments[name].tracking if markerset.markers[m].position_mm is not None}
        segments[name] = SegmentCalibration(
            cal.tracking,
            {m: p if m in cluster else tuple(float(v) * scale for v in p) for m, p in cal.markers_mm.items()},
        )
    return dataclasses.replace(subject, segments=segments)


def scale_of(points_mm: np.ndarray, template_mm: np.ndarray) -> float:
    """The template's scale for ``points_mm`` (N, 3) mm: the mean height of the three highest points over the
    template's (M, 3) mm, within :data:`SCALES`, rounded to :data:`SCALE_STEP`."""
    z = np.sort(points_mm[np.isfinite(points_mm).all(axis=1), 2])[-3:]
    top = np.sort(template_mm[np.isfinite(template_mm).all(axis=1), 2])[-3:].mean()
    scale = float(np.clip(z.mean() / top, *SCALES)) if len(z) else 1.0
    return round(scale / SCALE_STEP) * SCALE_STEP


class TemplateIdentifier(SubjectIdentifier):
    """A :class:`.acquire.SubjectIdentifier` of the template subject, with the template's tolerances and a tighter
    limit on the turn of two neighbouring segments' ways: the child turned by at most :data:`MAX_TURN_DEG` from its
    standing orientation relative to the parent. With the template's wide joint gate (4 × :data:`JOINT_MM`), a foot
    turned heel for toe still puts its ankle near the shank's; no joint turns a segment half round. Segments seen in
    part are not sought (``in_part``): within the template's centimetres, a segment posed by two markers and a
    joint, or found by three on points of its own beside a better way elsewhere, fits by chance."""

    def __init__(self, markerset: MarkerSet, scale: float = 1.0):
        subject = template_subject(markerset, scale)
        super().__init__(
            markerset,
            subject,
            tol_mm=TOL_MM,
            sigma_mm=SIGMA_MM,
            joint_mm=JOINT_MM,
            max_turn_deg=MAX_TURN_DEG,
            in_part=False,
        )


class TemplateIdentifiers:
    """The template's identification, in process (:class:`.background.Identifiers`): each :class:`Ask` answered at
    once by the :class:`TemplateIdentifier` of the template scaled to its points (:func:`scale_of`), its segments
    kept as :meth:`_supported` says. :attr:`identifier` is the one at scale 1 (its joint tree and markers are every
    scale's)."""

    def __init__(self, markerset: MarkerSet):
        self.markerset = markerset
        self.identifier = TemplateIdentifier(markerset)
        self.template_mm = atlas.template(markerset)[0]
        self._identifiers = {1.0: self.identifier}
        self._answer: Answer | None = None
        self.busy = False
        self.delay_frames = 0
        self.scale = 1.0
        """The scale of the last identification."""

    def ask(self, question: Ask) -> None:
        if self.busy:
            raise ValueError("identifier: a question is out already")
        start = time.perf_counter()
        self.scale = scale_of(question.points_mm, self.template_mm)
        if self.scale not in self._identifiers:
            self._identifiers[self.scale] = TemplateIdentifier(self.markerset, self.scale)
        found = self._supported(self._identifiers[self.scale].process(question.points_mm))
        self._answer, self.busy = Answer(question.tag, found, time.perf_counter() - start), True

    def _supported(self, found: Identification) -> Identification:
        """``found`` with only the segments that keep :data:`SUPPORTED_MARKERS` labels after the doubt, each with
        its chain to the root, and the root only when found with :data:`ROOT_MARKERS` markers (in doubt or not) or
        with two of its children kept: with the template's tolerances a segment's way fits wrongly more often."""
        names, parents = self.markerset.names, self.identifier.parents
        members = {
            s: [names.index(m) for m in self.identifier.subject.segments[s].markers_mm]
            for s in self.identifier.segments
        }
        labelled = {s: int((found.point[members[s]] >= 0).sum()) for s in members}
        fits = {s: s in found.segments and labelled[s] >= SUPPORTED_MARKERS for s in members}
        kept: list[str] = []
        for s in self.identifier.segments:  # parents before children
            if s in parents:
                ok = fits[s] and parents[s] in kept
            else:
                placed = labelled[s] + sum(names[m] in found.in_doubt for m in members[s])
                ok = fits[s] and (placed >= ROOT_MARKERS or sum(fits[c] for c, p in parents.items() if p == s) >= 2)
            if ok:
                kept.append(s)
        keep = np.zeros(len(names), bool)
        for s in kept:
            keep[members[s]] = True
        return dataclasses.replace(found, point=np.where(keep, found.point, -1), segments=tuple(kept))

    def answer(self, wait_s: float = 0.0) -> Answer | None:
        answer, self._answer, self.busy = self._answer, None, False
        return answer

    def use(self, subject: Subject) -> None:
        raise ValueError("template identification: a subject's geometry is identified by its own identifier")

    def close(self) -> None:
        pass


class SelfCalibration:
    """The subject calibrated from its own walking (module docstring), frame set by frame set (:meth:`add`). The
    state for ``status``: :attr:`source`, :attr:`frames`, :attr:`waiting_for`."""

    def __init__(self, markerset: MarkerSet, *, window_frames: int = WINDOW_FRAMES):
        self.markerset = markerset
        self.window_frames = window_frames
        self.subject = template_subject(markerset)
        """The geometry to track with: the template's (scale 1), each marker's replaced by where it was seen once
        its segment's pose is known (:meth:`_grown`); the calibrated subject in the end."""
        self.identifiers = TemplateIdentifiers(markerset)
        self.source = "template"
        """"template" until the subject is calibrated, then "self-calibrated"."""
        self.frames: tuple[int, int] | None = None
        """The first and last frame set (the pipeline's count, from 1) of the window calibrated from."""
        self.waiting_for: tuple[str, ...] = needed(markerset)
        """The markers the segment model needs that the window so far has too seldom labelled, or not confirmed."""
        self._needed = np.array([n in needed(markerset) for n in markerset.names])
        self._seen: set[tuple[str, str]] = set()
        """(segment, marker) whose place in :attr:`subject` was seen, not the template's."""
        self._window: list[np.ndarray] = []
        self._first = 0
        self._acquisition = 0
        self._agreed = np.full((len(markerset.names), 2), -1)
        """Per marker, the first and last frame set in which a template identification agreed with its label."""

    def add(self, frame: int, positions_mm: np.ndarray, acquisition: int) -> Subject | None:
        """Take frame set ``frame``'s labelled markers (M, 3) mm (NaN: not labelled), labelled since the
        ``acquisition``-th identification from nothing (0: none yet). Returns the geometry to track with from now
        on when it has changed (:attr:`subject`: grown by markers seen for the first time, or calibrated from the
        window, then :attr:`source` is "self-calibrated"), else None."""
        if self.source != "template" or acquisition == 0:
            return None
        positions = np.array(positions_mm, dtype=float)
        if acquisition != self._acquisition:  # identified from nothing again: other labels, none confirmed
            self._acquisition, self._window = acquisition, []
            self._agreed[:] = -1
        if not self._window:
            self._first = frame
        self._window.append(positions)
        if len(self._window) > self.window_frames:
            self._window.pop(0)
            self._first += 1
        window = np.stack(self._window)
        enough = np.isfinite(window).all(axis=2).mean(axis=0) >= SEEN_FRACTION
        enough &= self.confirmed
        self.waiting_for = tuple(n for n, w, e in zip(self.markerset.names, self._needed, enough) if w and not e)
        if len(window) < self.window_frames or self.waiting_for:
            return self._grown(positions)
        try:
            subject = calibrate(
                self.markerset,
                window,
                static=f"self-calibrated from frames {self._first}-{frame}, template identification",
            )
        except CalibrationError as e:
            log.debug("self-calibration from frames %d-%d: %s", self._first, frame, e)
            return self._grown(positions)
        problem = self._problem(subject, window)
        if problem:
            log.info("self-calibration from frames %d-%d refused: %s", self._first, frame, problem)
            self._window = []
            return self._grown(positions)
        self.subject, self.source, self.frames = subject, "self-calibrated", (self._first, frame)
        log.info("subject calibrated from frames %d-%d of the walk, template identification", self._first, frame)
        return subject

    def settled(self, frame: int) -> bool:
        """Whether frame set ``frame`` is :data:`CHECK_FRAMES` or more past the window calibrated from (until
        then, the pipeline looks at once for a segment lost when the tracker started on the subject's geometry)."""
        return self.frames is not None and frame >= self.frames[1] + CHECK_FRAMES

    @property
    def confirmed(self) -> np.ndarray:
        """(M,) bool: the markers whose labels template identifications :data:`CONFIRM_FRAMES` apart agreed with."""
        return self._agreed[:, 1] - self._agreed[:, 0] >= CONFIRM_FRAMES

    def published(self, labelled: LabelledMarkers) -> LabelledMarkers:
        """``labelled`` with only the :attr:`confirmed` labels (the others' points unlabelled), each of source
        ``template``: until then a label from the template is in doubt."""
        ok = self.confirmed & (labelled.point >= 0)
        point = np.where(ok, labelled.point, -1)
        free = np.ones(len(labelled.markers), bool)
        free[point[ok]] = False
        return dataclasses.replace(
            labelled,
            positions_mm=np.where(ok[:, None], labelled.positions_mm, np.nan),
            point=point,
            reidentified=labelled.reidentified & ok,
            unlabelled=np.flatnonzero(free),
            source=sources(point, "template"),
        )

    def check(self, frame: int, labelled: LabelledMarkers) -> tuple[np.ndarray, bool] | None:
        """Every :data:`CHECK_FRAMES` frame sets, identify frame set ``frame`` from the template again and compare
        with the tracker's ``labelled``: the markers it labels on the same point agree; a marker it puts on another
        point, or whose point it gives another marker, disagrees: its confirmation starts again, its place in
        :attr:`subject` is learnt again, and so is the window. Returns None, or the identification's labelled
        markers (M, 3) mm and whether the tracker starts again from them (it disagrees: the tracker's geometry is
        partly the template's, the identification checks the whole chain) or only takes those it had not labelled,
        on points it left free (NaN elsewhere)."""
        if self.source != "template" or self._acquisition == 0 or frame % CHECK_FRAMES:
            return None
        points = labelled.markers.points_mm
        self.identifiers.ask(Ask(frame, points))
        found = self.identifiers.answer().found
        ours, theirs = labelled.point, found.point
        same = (ours >= 0) & (ours == theirs)
        taken = np.zeros(len(points) + 1, int)  # the tracker's marker on each point, +1 (0: none)
        taken[ours[ours >= 0]] = np.flatnonzero(ours >= 0) + 1
        other = np.where(theirs >= 0, taken[np.maximum(theirs, 0)] - 1, -1)  # (M,) the tracker's marker there
        differs = ((ours >= 0) & (theirs >= 0) & ~same) | ((other >= 0) & (other != np.arange(len(ours))))
        differs[other[(other >= 0) & (other != np.arange(len(ours)))]] = True
        self._agreed[same & (self._agreed[:, 0] < 0), 0] = frame
        self._agreed[same, 1] = frame
        if differs.any():
            names = [n for n, d in zip(self.markerset.names, differs) if d]
            self._agreed[differs] = -1
            self._window = []
            self._seen = {(s, m) for s, m in self._seen if m not in names}
            log.info(
                "template identification of frame %d disagrees with the labels of %s: not confirmed",
                frame,
                ", ".join(names),
            )
            return found.positions(points), True
        new = (ours < 0) & (theirs >= 0) & (other < 0)
        return (np.where(new[:, None], found.positions(points), np.nan), False) if new.any() else None

    def _grown(self, positions: np.ndarray) -> Subject | None:
        """:attr:`subject` with the markers labelled in ``positions`` (M, 3) mm for the first time on a segment
        placed where they are, in the segment's LCS as its markers seen before (or else the template's) fit it;
        None when there are none."""
        names, segments, grown = self.markerset.names, dict(self.subject.segments), False
        for name, cal in self.subject.segments.items():
            markers = list(cal.markers_mm)
            measured = positions[[names.index(m) for m in markers]]
            ok = np.isfinite(measured).all(axis=1)
            fresh = ok & np.array([(name, m) not in self._seen for m in markers])
            if not fresh.any() or ok.sum() < 3:
                continue
            known = ok & ~fresh
            use = known if known.sum() >= 3 else ok
            ref = np.array([cal.markers_mm[m] for m in markers])
            pose, _ = rigid.fit(ref, np.where(use[:, None], measured, np.nan)[None])
            if not pose.valid[0]:
                continue
            local = pose.to_lcs(measured[None])[0]
            coords = dict(cal.markers_mm)
            for i in np.flatnonzero(fresh):
                coords[markers[i]] = tuple(float(v) for v in local[i])
                self._seen.add((name, markers[i]))
            segments[name], grown = SegmentCalibration(cal.tracking, coords), True
        if not grown:
            return None
        self.subject = dataclasses.replace(self.subject, segments=segments)
        return self.subject

    def _problem(self, subject: Subject, window: np.ndarray) -> str:
        """Why the window's ``subject`` cannot be taken ("": it can): a segment built from its landmarks in too
        few of the frames, or a marker further than :data:`RIGID_MM` from its place by its segment's fit."""
        poses = self.markerset.build(window)
        for name, cal in subject.segments.items():
            if poses[name].valid.mean() < SEEN_FRACTION:
                return f"segment {name}: its landmarks are together in too few frames"
            markers = list(cal.markers_mm)
            ref = np.array([cal.markers_mm[m] for m in markers])
            measured = window[:, [self.markerset.index(m) for m in markers]]
            pose, _ = rigid.fit(ref, measured)
            off = np.linalg.norm(measured - pose.to_gcs(ref[None]), axis=2)
            if np.nanmax(off, initial=0.0) > RIGID_MM:
                worst = markers[int(np.nanargmax(np.nanmax(off, axis=0)))]
                return f"segment {name}: {worst} is {np.nanmax(off):.0f} mm off its rigid place"
        return ""
