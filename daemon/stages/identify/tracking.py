"""Frame-to-frame tracking of labelled markers: ``process(Markers3D) -> LabelledMarkers``.

Each frame:

1. **Prediction** (:meth:`Tracker.predict`, also handed to the correspondence stage). A marker carried by a segment
   that was tracked in the last frame is placed by the segment's pose extrapolated at constant velocity (``O``
   linearly, ``R`` by repeating the last rotation step), with the marker's coordinates in the segment (the
   subject's static calibration), plus the marker's last deviation from that rigid geometry (skin moves). So a
   rigid cluster predicts its hidden members. Its gate is ``gate_mm`` plus twice the running RMS of the deviation.
   Other markers coast on their own last velocity for ``coast_frames`` frames, gated at ``coast_gate_mm``, growing
   by ``coast_growth_mm`` per frame unseen.
2. **Assignment**: a label takes the point its own prediction found in the correspondence stage, when within its
   gate; the other labels take points by a global optimal matching of squared distances
   (:func:`scipy.optimize.linear_sum_assignment`), each pair gated by its marker's gate, leaving alone the points
   that an unlabelled trajectory's prediction found.
3. **Swap check** (:meth:`Tracker._check_swaps`): the segments are fitted to their assigned markers
   (:func:`mocapd.daemon.stages.model.rigid.fit`, all segments in one batched call), and each segment's labelled markers
   are checked against its rigid geometry (the subject's, with each marker's last deviation): each marker's distance
   from its place by the fit, and every distance between two of its markers. A segment off in either by more than
   :data:`QUESTION_FRACTION` of ``rigid_mm`` is in question (:data:`SWAP_SEGMENTS` of them at most in a frame):
   every way its labelled markers fit within ``rigid_mm`` among the points they hold and those within their gates
   (:func:`.geometry.rigid_matches`, other segments' points included) is found. Each way, and the labels the
   segment has, is fitted again and costed alike (:func:`_way_costs`: a marker not found or beyond ``rigid_mm``
   counts as one at ``rigid_mm``). When the best way gives a label another point, and beats the labels the segment
   has by ``DOUBT_SIGMAS``² in units of its own RMS error (at least ``NOISE_FLOOR_MM``), or leaves out one that is
   more than ``rigid_mm`` off, a swap is detected (:class:`SwapCounts`): it is corrected (the labels moved to the
   best way's points, a label of another segment on one of them released) when the best way beats every other way
   by as much, as a lost cluster must to be found again, and places every label in question; otherwise those
   labels and those the near ways give other points are dropped, and not given a point again in that frame. A
   way that fits no better than the labels the segment has is no evidence against them: they were assigned by
   prediction, and a segment whose markers fit another way about as well (cadop's forefoot, three markers in a
   line with the heel as far from each: shifted one place, or its ends exchanged) keeps them.
4. **Rigid check**: a marker that moved more than ``rigid_mm`` from its place by the fit (and its last deviation) is
   released, the worst first, while its segment keeps three markers; of a segment's three, the one whose two
   distances to the others are both more than ``rigid_mm`` off.
5. **Re-identification**, in the same frame: a missing marker of a segment tracked now is placed by the segment's
   pose and takes a free point within ``rigid_mm`` (plus twice its spread) of that place, by optimal matching. A
   segment with no pose this frame is searched for among the free points near where it was last, together with
   those of its markers still labelled (:func:`.geometry.rigid_matches` on the inter-marker distances of its
   tracking cluster, the markers worn in dynamic trials), found when :data:`REACQUIRE_MARKERS` of them match in one
   way only (a symmetric cluster that fits its points either way, with no held marker to tell, waits), and
   its other markers are placed by its new pose: a cluster coming back from behind the body is labelled in the
   frame it reappears.
6. A marker whose segments all lack a pose is released when it is labelled after frames unseen, on a point of two
   cameras, or on one further from its prediction than half its distance to a neighbour marker: coasting alone, with
   its gate grown, is not evidence enough for a label, the point of two rays its own prediction made may be two
   markers' rays crossing (a shank marker coasted on such points 13-18 mm off it for frames, cadop walking in), and
   a forefoot of three markers 30 mm apart on one line, identified in swing with no velocity yet, took its
   neighbours' points 40 mm on (sample03 walking in).
7. Points left are **unlabelled**: they are kept, followed as anonymous trajectories (so that they are predicted
   too), and published as unlabelled, never forced onto a label.

In every fit, the root seen in part (a pelvis of two labelled markers: its PSIS hidden walking in towards the
cameras) is posed by its markers and its children's origins, the hip centres, where the thighs posed by their own
markers place them (:meth:`Tracker._by_joints`), as the identification poses it (:mod:`.joints`); it is then
tracked, its hidden markers predicted and re-identified, its confidence no more than its children's.

Without a subject (the static trial, before it is calibrated) steps 3 to 6 are skipped: predictions come from
each marker's own motion.

Each frame's labels say how each was obtained (``source``, one of :data:`SOURCES`), and each segment how far its
labels are to be trusted (``confidence``, :meth:`Tracker._confidence`).
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import logging
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from mocapd.daemon.core.config import TrackingConfig
from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.geometry import GroupFit, rigid_matches
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.rigid import Pose
from mocapd.daemon.stages.model.subject import Subject
from mocapd.daemon.stages.reconstruct.correspond import Markers3D

from . import atlas
from .acquire import ANCHORED_POINTS, JOINT_GATE, JOINT_MM, SIGMA_MM, SUPPORTED_MARKERS
from .joints import anchored_fit, joint_tree, joint_weight

log = logging.getLogger(__name__)

_UNMATCHED = 1e12
"""Assignment cost of a pair beyond its gate (such pairs are dropped)."""
NEVER = 1 << 30
"""The age of a marker never seen."""
REACQUIRE_POINTS = 10
"""A lost segment is searched for among at most this many points (its held ones and the nearest free ones): the
search tries every ordered triple of them, so that its cost stays bounded in a frame crowded with points."""
REACQUIRE_SEGMENTS = 2
"""At most this many lost segments are searched for in a frame, in turn. A search costs milliseconds when much is
lost, and a daemon that falls behind drops frame sets, then loses labels: searching for every lost segment in every
frame would make it fall further behind."""
REACQUIRE_MARKERS = 4
"""A lost segment is found again when this many markers of its tracking cluster match: three agree with some triple
of unrelated points too often (ten stray points near a hidden pelvis gave it a false pose), and three markers fit
their own mirror image (a left foot of three tracking markers fits the right foot). A segment of fewer tracking
markers is left to the identification from the subject's geometry (:mod:`.acquire`), which checks it against the
chain."""
DOUBT_SIGMAS = 3.0
NOISE_FLOOR_MM = 1.0
"""A lost cluster found among free points is taken only when its fit beats every other way the cluster fits them
by ``DOUBT_SIGMAS``² in units of its markers' spread (their running RMS deviation from the rigid geometry, at least
``NOISE_FLOOR_MM``): the sum of squared errors of the other way exceeds the best's by that much."""
SPREAD_RATE = 0.05
"""Weight of a new frame in the running RMS of a marker's deviation from its segment's rigid geometry."""
QUESTION_FRACTION = 0.5
"""A segment is in question (checked for a swap) when a marker is more than this fraction of ``rigid_mm`` from its
place by the fit, or two markers' distance is off by as much. Less than the rigid check's ``rigid_mm``: a cluster
whose two markers are exchanged may fit its points almost as well as their mirror image (the CAST thigh plate, its
front and rear markers exchanged, with the epicondyle in its plane of symmetry: 9 mm at most), and a segment in
question whose labels fit best costs only the search."""
SOLID_CAMERAS = 3
"""The swap check corrects labels only onto points this many cameras see, by a way of :data:`REACQUIRE_MARKERS`
markers or more (otherwise it drops them): a point of two rays is one a prediction made, and may be two markers'
rays crossing (cadop walking in: its forefoot "corrected" onto two such points 22 mm off, and a shank of three
markers, one a ghost, that fitted its knee marker's point to the malleolus)."""
TWO_RAYS_FRACTION = 0.7
"""A marker on a point of two cameras is released by the rigid check beyond this fraction of ``rigid_mm`` from its
place, and re-identified on one within this fraction of its gate: two rays that cross near a prediction may be
two markers' (walk2's LSK4 on such a point 17 mm from it, 7.7 mm from its place by its shank of six; 99 % of the
right ones within 6-10 mm)."""
JOINT_WEIGHT = joint_weight(JOINT_MM, SIGMA_MM)
"""How many times a marker counts against a joint when a segment seen in part is posed by its neighbours' joints
(:meth:`Tracker._by_joints`), as in the identification (:mod:`.joints`)."""
SWAP_SEGMENTS = 3
"""At most this many segments in question are checked for a swap in a frame, those whose markers are the furthest
off first (each search costs about as much as a lost segment's); the others' markers off their geometry by more
than ``rigid_mm`` are released by the rigid check."""

SOURCES = ("tracked", "static", "subject", "template", "reacquired", "corrected")
"""How a label was obtained (``LabelledMarkers.source``; the ``markers`` message's ``source``): ``tracked`` from the
frame before (re-identified by its segment's pose after frames unseen included); in this frame by the standing-pose
labeller (``static``), by the identification from the subject's geometry (``subject``: the subject's first), from
the marker set's template (``template``), again after its subject or segment was lost (``reacquired``: an
identification after the first, a lost segment's, a lost cluster found again), or by the swap check
(``corrected``)."""


_SOURCE_DTYPE = f"U{max(map(len, SOURCES))}"


class _Fit(NamedTuple):
    """The segments' fit to one frame's labels (:meth:`Tracker._fit`)."""

    pose: Pose  # S frames (NaN: no pose)
    departure: np.ndarray  # (R, 3) mm each row's offset from its place by the pose (NaN: unmeasured or no pose)
    anchored: np.ndarray  # (S,) bool the segments posed with their neighbours' joints (Tracker._by_joints)


@dataclasses.dataclass
class SwapCounts:
    """The swap check's counters since the tracker was made: segments whose labels were found swapped
    (``detected``: the best way its markers fit the points gives a label another point, or leaves out one that is
    off), then ``corrected`` or their doubtful labels ``dropped``; ``detected = corrected + dropped``."""

    detected: int = 0
    corrected: int = 0
    dropped: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class LabelledMarkers:
    """The labelled markers of one frame set. ``names`` (M,) the marker set's markers; ``positions_mm`` (M, 3), NaN
    where a marker is not seen; ``point`` (M,) each marker's point in ``markers`` (−1: not seen); ``reidentified``
    (M,) markers labelled in this frame after one or more frames unseen; ``unlabelled`` (U,) the points that have
    no label; ``markers`` the frame's unlabelled 3-D points, with their rays and residuals; ``source`` (M,) str how
    each label was obtained (one of :data:`SOURCES`; "" where not labelled); ``confidence`` (S,) per segment of
    ``segments`` (the subject's; none without one), in [0, 1] (:meth:`Tracker._confidence`);
    ``identification_age`` when an identification of the subject was answered in this frame set, how many frame sets
    before it the question was asked (0: in this one; None: no answer; :mod:`.pipeline`)."""

    names: tuple[str, ...]
    positions_mm: np.ndarray
    point: np.ndarray
    reidentified: np.ndarray
    unlabelled: np.ndarray
    markers: Markers3D
    source: np.ndarray
    segments: tuple[str, ...] = ()
    confidence: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    identification_age: int | None = None

    def with_source(self, source: str, where: np.ndarray) -> LabelledMarkers:
        """These labels, the source of those labelled ``where`` (M,) bool set to ``source``."""
        return dataclasses.replace(self, source=np.where(where & (self.point >= 0), source, self.source))


def sources(point: np.ndarray, source: str = "tracked") -> np.ndarray:
    """(M,) str: ``source`` for each marker labelled in ``point`` (M,), "" for the others (room for any of
    :data:`SOURCES`)."""
    out = np.full(len(point), "", dtype=_SOURCE_DTYPE)
    out[point >= 0] = source
    return out


class Tracker:
    """The identification stage (module docstring). ``subject``: the static calibration whose per-segment marker
    coordinates give the rigid geometry (None: own-motion prediction only). Start it with :meth:`start`."""

    def __init__(
        self, markerset: MarkerSet, subject: Subject | None = None, settings: TrackingConfig = TrackingConfig()
    ):
        self.markerset = markerset
        self.settings = settings
        self.names = markerset.names
        M = len(self.names)
        self.position = np.full((M, 3), np.nan)
        self.velocity = np.zeros((M, 3))
        self.age = np.full(M, NEVER)
        self._tracks = np.zeros((0, 3))  # anonymous trajectories: position, velocity, age
        self._track_velocity = np.zeros((0, 3))
        self._track_age = np.zeros(0, int)
        self._predicted = np.full((M, 3), np.nan)
        self._gate = np.full(M, np.nan)
        self._prediction = np.zeros((0, 3))
        self._prediction_gate_mm = np.zeros(0)
        self._stale = False
        """Whether a frame has been processed since the last :meth:`predict`."""
        self.swaps = SwapCounts()
        self.reacquired = 0
        """Lost segments found again by their clusters (:meth:`_reacquire`) since the tracker was made."""
        self._segments: list[str] = []
        if subject is not None:
            self._use(subject)

    # --- set-up -------------------------------------------------------------------------------------------------

    def _use(self, subject: Subject) -> None:
        """Take the rigid geometry of ``subject``: per segment, its markers' coordinates in the segment's LCS."""
        subject.check(self.markerset, "subject")
        names = self.names
        owner = atlas.owners(self.markerset)
        self._segments = list(subject.segments)
        rows = [[names.index(m) for m in names if m in cal.markers_mm] for cal in subject.segments.values()]
        self._row_marker = np.concatenate([np.array(r, dtype=int) for r in rows])
        self._row_segment = np.repeat(np.arange(len(rows)), [len(r) for r in rows])
        self._tracking_row = np.array(
            [
                names[m] in subject.segments[self._segments[s]].tracking
                for s, m in zip(self._row_segment, self._row_marker)
            ],
            dtype=bool,
        )
        reference = np.array(
            [
                subject.segments[self._segments[s]].markers_mm[names[m]]
                for s, m in zip(self._row_segment, self._row_marker)
            ],
            dtype=float,
        )
        starts = np.cumsum([0] + [len(r) for r in rows])
        self._fitter = GroupFit([np.arange(a, b) for a, b in zip(starts[:-1], starts[1:])], reference)
        self._reference = reference
        a, b = np.triu_indices(len(reference), 1)
        same = self._row_segment[a] == self._row_segment[b]
        self._pairs = (a[same], b[same])
        """Every two rows of one segment."""
        apart = np.linalg.norm(reference[a[same]] - reference[b[same]], axis=1)
        self._spacing = np.full(len(names), np.inf)
        np.minimum.at(self._spacing, self._row_marker[a[same]], apart)
        np.minimum.at(self._spacing, self._row_marker[b[same]], apart)
        """(M,) mm: each marker's distance to the nearest other marker of a segment carrying it."""
        self._segment_rows = (self._row_segment[None] == np.arange(len(rows))[:, None]).astype(float)
        """(S, R) 1 where a row is the segment's: sums over each segment's rows are one product."""
        self._segment_tracking = self._segment_rows * self._tracking_row
        self._lined = np.array(
            [
                _three_in_line(reference[(self._row_segment == g) & self._tracking_row], self.settings.rigid_mm)
                for g in range(len(rows))
            ]
        )
        """(S,) the segments three of whose tracking markers are on one line (within ``rigid_mm``): a fourth marker
        off it fixes the pose, but any point as far from the line fits it (cadop's forefoot and heel: the heel on a
        shank marker), so the tracker does not search for them (:meth:`_reacquire`)."""
        self._tracking_rows = np.maximum(self._segment_tracking.sum(axis=1), 1)
        # Which rows place each marker, best first: its owner segment's row, then the other segments carrying it.
        rank = np.array(
            [0 if owner.get(names[m]) == self._segments[s] else 1 for s, m in zip(self._row_segment, self._row_marker)]
        )
        by_rank = np.lexsort((rank, self._row_marker))
        per_marker = np.bincount(self._row_marker, minlength=len(names))
        self._marker_rows = np.full((len(names), max(per_marker.max(initial=0), 1)), -1)
        slot = np.arange(len(by_rank)) - np.repeat(np.cumsum(per_marker) - per_marker, per_marker)
        self._marker_rows[self._row_marker[by_rank], slot] = by_rank
        self._has_row = self._marker_rows >= 0
        self._on_segment = self._has_row.any(axis=1)
        self._marker_segments = np.where(self._has_row, self._row_segment[self._marker_rows], len(rows))
        """(M, k) the segments carrying each marker; ``len(rows)`` (no segment) pads."""
        index = {name: i for i, name in enumerate(self._segments)}
        tree = {c: (p, place) for c, (p, place) in joint_tree(self.markerset, subject).items() if c in index}
        anchors = [  # (segment, neighbour, the point in the neighbour's LCS, the same point in the segment's)
            (index[p], index[c], np.zeros(3), place) for c, (p, place) in tree.items() if p not in tree
        ]  # the root's, by its children's origins
        self._anchor_segment = np.array([a[0] for a in anchors], dtype=int)
        self._anchor_neighbour = np.array([a[1] for a in anchors], dtype=int)
        self._anchor_from = np.array([a[2] for a in anchors], dtype=float).reshape(-1, 3)
        self._anchor_at = np.array([a[3] for a in anchors], dtype=float).reshape(-1, 3)
        """The joints that pose a segment seen in part (:meth:`_by_joints`), each a point fixed in the neighbour's
        LCS (``_anchor_from``) and in the segment's (``_anchor_at``): the root's, by its children's origins
        (:mod:`.joints`). Not a child's by its origin where its parent places it: one joint and markers on a line
        fit the segment shifted one place along it (cadop's forefoot, three markers 30 mm apart, posed by its ankle
        as the identification poses it, took its neighbours' labels walking in: 2 wrong labels at 2.14 s, then 1064
        once the question for it found the pelvis)."""
        self._pose = self._no_pose()
        self._previous = self._no_pose()
        self._last_origin = np.full((len(self._segments), 3), np.nan)
        self._reacquire_turn = 0
        self._deviation = np.zeros((len(reference), 3))
        self._spread = np.zeros(len(reference))

    def _no_pose(self) -> Pose:
        S = len(self._segments)
        return Pose(np.full((S, 3, 3), np.nan), np.full((S, 3), np.nan))

    def start(self, positions_mm: np.ndarray, subject: Subject | None = None) -> None:
        """Begin with the markers at ``positions_mm`` (M, 3) (NaN: unknown), at rest; optionally take a subject's
        geometry now (after the static calibration), keeping the labels."""
        if subject is not None:
            self._use(subject)
        self.position = np.array(positions_mm, dtype=float)
        self.velocity = np.zeros_like(self.position)
        self.age = np.where(np.isfinite(self.position).all(axis=1), 0, NEVER)
        if self._segments:
            self._previous = self._no_pose()
            self._pose = self._fit(self.position).pose
            self._remember_origins()
        self.predict()

    def restart(self, positions_mm: np.ndarray) -> None:
        """Begin again with the markers at ``positions_mm`` (M, 3) (NaN: unknown), as :meth:`start` does, but with the
        motion of the unlabelled trajectories their points had, and forget the others (their points are labelled
        now): after an identification from nothing, so that a foot identified in swing is predicted where it swings
        to, not where it was (at rest, its next point is beyond its gate, and a ghost within it may take the label)."""
        new = np.isfinite(positions_mm).all(axis=1)
        velocity = self._followed(positions_mm, new)
        self._tracks = np.zeros((0, 3))
        self._track_velocity = np.zeros((0, 3))
        self._track_age = np.zeros(0, int)
        self.start(positions_mm)
        self.velocity = velocity
        if self._segments:
            self._previous = self._fit(self.position - velocity).pose  # a frame ago, by their own motion
        self._stale = True

    def adopt(self, positions_mm: np.ndarray) -> None:
        """Take the markers with finite ``positions_mm`` (M, 3) as seen in the last frame (their labels found by an
        identification, for segments the tracker had lost), keeping the others' state; the segments' poses are
        fitted again. Call it after :meth:`process`, before the next prediction."""
        new = np.isfinite(positions_mm).all(axis=1)
        velocity = self._followed(positions_mm, new)
        self.position = np.where(new[:, None], positions_mm, self.position)
        self.velocity = np.where(new[:, None], velocity, self.velocity)
        self.age = np.where(new, 0, self.age)
        if self._segments:
            seen = np.where((self.age == 0)[:, None], self.position, np.nan)
            pose = self._fit(seen).pose
            before = self._fit(seen - self.velocity).pose  # a frame ago, by the markers' own motion
            fresh = _posed(pose) & ~_posed(self._pose)
            self._previous = Pose(
                np.where(fresh[:, None, None], before.R, self._previous.R),
                np.where(fresh[:, None], before.O, self._previous.O),
            )
            self._pose = pose
            self._remember_origins()
        self._stale = True

    def _followed(self, positions_mm: np.ndarray, new: np.ndarray) -> np.ndarray:
        """(M, 3) mm/frame: for each ``new`` (M,) marker, the velocity of the unlabelled trajectory its point in
        ``positions_mm`` (M, 3) was followed on in the last frame (0 where none was), those trajectories taken out."""
        velocity = np.zeros((len(new), 3))
        if not len(self._tracks) or not new.any():
            return velocity
        d = np.linalg.norm(positions_mm[new][:, None] - self._tracks[None], axis=2)
        nearest = np.argmin(d, axis=1)
        same = d[np.arange(len(nearest)), nearest] < 1e-6
        velocity[np.flatnonzero(new)[same]] = self._track_velocity[nearest[same]]
        keep = np.ones(len(self._tracks), bool)
        keep[nearest[same]] = False
        self._tracks, self._track_velocity = self._tracks[keep], self._track_velocity[keep]
        self._track_age = self._track_age[keep]
        return velocity

    def copy(self) -> Tracker:
        """A tracker in this one's state that goes on on its own: what changes in place is copied (the learnt
        deviations and their spread, the unlabelled trajectories, the swap counts); the rest is replaced, never
        changed, from frame to frame, and shared (the subject's geometry above all)."""
        other = copy.copy(self)
        for name in ("_deviation", "_spread", "_tracks", "_track_velocity", "_track_age"):
            if name in vars(self):  # (the first two once there is a subject)
                setattr(other, name, getattr(self, name).copy())
        other.swaps = dataclasses.replace(self.swaps)
        return other

    def confidence(self, positions_mm: np.ndarray) -> np.ndarray:
        """(S,) each segment's confidence (:meth:`_confidence`) with the markers at ``positions_mm`` (M, 3) (NaN:
        not labelled): for labels found outside :meth:`process` (an identification)."""
        return self._confidence(self._fit(positions_mm)) if self._segments else np.zeros(0)

    def posed(self, positions_mm: np.ndarray) -> np.ndarray:
        """(S,) bool: the segments whose pose the markers at ``positions_mm`` (M, 3) (NaN: not labelled) fix (none
        without a subject)."""
        return _posed(self._fit(positions_mm).pose) if self._segments else np.zeros(0, bool)

    @property
    def segments(self) -> tuple[str, ...]:
        """The subject's segments, in the order of :attr:`tracked`."""
        return tuple(self._segments)

    @property
    def tracked(self) -> np.ndarray:
        """(S,) bool: the segments of the subject with a pose in the last frame (none without a subject)."""
        return _posed(self._pose) if self._segments else np.zeros(0, bool)

    # --- prediction -----------------------------------------------------------------------------------------------

    @property
    def prediction(self) -> np.ndarray:
        """The predicted positions (M + T, 3) mm for the next frame (:meth:`predict`), for the correspondence
        stage ..."""
        return self.predict() if self._stale else self._prediction

    @property
    def prediction_gate_mm(self) -> np.ndarray:
        """... and how far (M + T,) mm the markers may be from them."""
        if self._stale:
            self.predict()
        return self._prediction_gate_mm

    def predict(self) -> np.ndarray:
        """The predicted positions (M + T, 3) mm for the next frame: the M labels in marker-set order, then the T
        unlabelled trajectories; NaN where there is none. A frame's :meth:`process` leaves it to be made when it is
        first needed (:attr:`prediction`, or the next frame's :meth:`process`): called between frames, it is off
        the next frame's time, as the live worker does once a frame's messages are out."""
        s = self.settings
        coast = self.age <= s.coast_frames
        pred = np.where(coast[:, None], self.position + self.velocity * (self.age[:, None] + 1), np.nan)
        gate = np.where(coast, s.coast_gate_mm + s.coast_growth_mm * self.age, np.nan)
        if self._segments:
            placed, spread = self._placed(self._extrapolated())
            by_segment = np.isfinite(placed[:, 0])
            pred = np.where(by_segment[:, None], placed, pred)
            gate = np.where(by_segment, s.gate_mm + 2 * spread, gate)
        self._predicted, self._gate = pred, gate
        tracks = self._tracks + self._track_velocity * (self._track_age[:, None] + 1)
        self._prediction = np.concatenate([pred, tracks])
        self._prediction_gate_mm = np.concatenate([gate, s.coast_gate_mm + s.coast_growth_mm * self._track_age])
        self._stale = False
        return self._prediction

    def _extrapolated(self) -> Pose:
        """The segments' poses one frame on, at constant velocity (the current pose where the last is unknown)."""
        R, O = self._pose.R, self._pose.O
        both = (_posed(self._pose) & _posed(self._previous))[:, None]
        R_next = np.where(both[:, :, None], R @ np.swapaxes(self._previous.R, 1, 2) @ R, R)
        return Pose(R_next, np.where(both, 2 * O - self._previous.O, O))

    def _placed(self, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
        """(M, 3) mm: each marker placed by the first segment carrying it whose pose is known (NaN: none), plus its
        last deviation from that segment's rigid geometry (skin moves); and (M,) the spread of that deviation."""
        at = self._fitter.place(pose) + self._deviation  # (R, 3) each row by its segment
        usable = np.isfinite(at[:, 0])[self._marker_rows] & self._has_row  # (M, k)
        row = self._marker_rows[np.arange(len(usable)), usable.argmax(axis=1)]
        has = usable.any(axis=1)
        out = np.full(self.position.shape, np.nan)
        out[has] = at[row[has]]
        return out, np.where(has, self._spread[row], 0.0)

    # --- one frame ------------------------------------------------------------------------------------------------

    def process(self, markers: Markers3D) -> LabelledMarkers:
        """Label one frame's points (module docstring), given the prediction of the last :meth:`predict` (made now
        if it is due)."""
        if self._stale:
            self.predict()
        X = markers.points_mm
        point = self._assign(markers)
        source = np.full(len(point), "tracked", dtype=_SOURCE_DTYPE)
        confidence = np.zeros(0)
        if self._segments:
            fit = self._fit(_at(X, point))
            doubt = np.zeros(len(point), bool)
            solid = markers.n_cameras >= SOLID_CAMERAS
            fit = self._check_swaps(point, X, solid, fit, source, doubt)
            fit = self._check_rigid(point, X, solid, fit)
            free = _free(point, len(X))
            if free.any():
                taken = self._reidentify(point, X, solid, fit.pose, free, doubt)
                found = self._reacquire(point, X, fit.pose, free, doubt)
                if taken.any() or found.any():
                    fit = self._fit(_at(X, point))
                if (
                    found.any() and self._reidentify(point, X, solid, fit.pose, free, doubt).any()
                ):  # placed by the new poses
                    fit = self._fit(_at(X, point))
                source[found] = "reacquired"
            self._release_unconfirmed(point, X, fit.pose, solid)
            confidence = self._confidence(fit)
            self._learn(fit)
            self._previous, self._pose = self._pose, fit.pose
            self._remember_origins()
        reidentified = (point >= 0) & (self.age > 0)
        unlabelled = np.flatnonzero(_free(point, len(X)))
        measured = _at(X, point)
        self._update(measured)
        self._follow(X[unlabelled])
        self._stale = True
        source[point < 0] = ""
        return LabelledMarkers(
            self.names, measured, point, reidentified, unlabelled, markers, source, self.segments, confidence
        )

    def _assign(self, markers: Markers3D) -> np.ndarray:
        """(M,) each label's point: the point its own prediction found in the correspondence stage, when within its
        gate; the other labels and points by the optimal assignment, except points an unlabelled trajectory's
        prediction found (those stay unlabelled here; the segments' geometry may label them next)."""
        X, M = markers.points_mm, len(self.names)
        point = np.full(M, -1)
        hinted = np.flatnonzero((markers.predicted >= 0) & (markers.predicted < M))
        label = markers.predicted[hinted]
        near = ((X[hinted] - self._predicted[label]) ** 2).sum(axis=1) <= self._gate[label] ** 2
        point[label[near]] = hinted[near]
        free = markers.predicted < M
        free[hinted[near]] = False
        if free.any():
            rest = _assign(np.where((point < 0)[:, None], self._predicted, np.nan), X, self._gate, free)
            point = np.where(rest >= 0, rest, point)
        return point

    def _fit(self, measured: np.ndarray) -> _Fit:
        """The segments' fit to the markers ``measured`` (M, 3) mm (NaN: not labelled), those its rigid fit cannot
        pose posed by their neighbours' joints where they can be (:meth:`_by_joints`)."""
        rows = measured[self._row_marker]
        pose, _ = self._fitter.fit(rows)
        pose, anchored = self._by_joints(pose, rows)
        return _Fit(pose, rows - self._fitter.place(pose), anchored)

    def _by_joints(self, pose: Pose, rows: np.ndarray) -> tuple[Pose, np.ndarray]:
        """``pose`` (S frames) with the segments its fit of the rows ``rows`` (R, 3) mm could not pose, but which
        have two labelled markers or more, posed by them and their neighbours' joints (:mod:`.joints`,
        :attr:`_anchor_segment`): the root by its children's origins (a pelvis whose PSIS no two cameras see, by its
        two ASIS and the hip centres), :data:`~.acquire.ANCHORED_POINTS` points in all, each marker weighted against
        a joint as the identification weighs them (:data:`~.acquire.JOINT_MM` against :data:`~.acquire.SIGMA_MM`).
        Only neighbours posed by :data:`~.acquire.SUPPORTED_MARKERS` of their own markers pose another (no chain of
        joints alone), and a pose that places a marker more than ``rigid_mm``, or a joint more than
        :data:`~.acquire.JOINT_GATE` spreads, from where it is seen is no pose: the segment stays untracked. Also
        (S,) bool the segments so posed."""
        own = _posed(pose)
        anchored = np.zeros(len(own), bool)
        if own.all() or not len(self._anchor_segment):
            return pose, anchored
        seen = self._segment_rows @ np.isfinite(rows[:, 0])  # (S,) each segment's rows measured
        usable = (~own & (seen >= 2))[self._anchor_segment] & (own & (seen >= SUPPORTED_MARKERS))[
            self._anchor_neighbour
        ]
        if not usable.any():
            return pose, anchored
        R, O = pose.R.copy(), pose.O.copy()
        for s in np.unique(self._anchor_segment[usable]):
            use = usable & (self._anchor_segment == s)
            if seen[s] + use.sum() < ANCHORED_POINTS:
                continue
            n = self._anchor_neighbour[use]
            anchors = np.einsum("ai,aij->aj", self._anchor_from[use], R[n]) + O[n]  # in the GCS
            mine = self._row_segment == s
            reference, at = self._reference[mine], self._anchor_at[use]
            fitted = anchored_fit(reference, at, rows[mine][None], anchors[None], JOINT_WEIGHT)
            if not fitted.valid[0]:
                continue
            with np.errstate(invalid="ignore"):
                marker_off = np.linalg.norm(fitted.to_gcs(reference[None])[0] - rows[mine], axis=1)
                joint_off = np.linalg.norm(fitted.to_gcs(at[None])[0] - anchors, axis=1)
            if np.nanmax(marker_off) > self.settings.rigid_mm or joint_off.max() > JOINT_GATE * JOINT_MM:
                continue
            R[s], O[s] = fitted.R[0], fitted.O[0]
            anchored[s] = True
        return Pose(R, O), anchored

    def _check_swaps(
        self,
        point: np.ndarray,
        X: np.ndarray,
        solid: np.ndarray,
        fit: _Fit,
        source: np.ndarray,
        doubt: np.ndarray,
    ) -> _Fit:
        """Step 3 of the module docstring, given the ``fit`` (:meth:`_fit`) of the labels ``point`` (M,) among the
        points X (N, 3) (``solid`` (N,): those :data:`SOLID_CAMERAS` see): ``point`` corrected or its doubtful labels
        dropped (in place), the labels corrected marked in ``source`` (M,) and those dropped in ``doubt`` (M,) bool;
        the fit again when anything changed."""
        tol = QUESTION_FRACTION * self.settings.rigid_mm
        off = fit.departure - self._deviation
        error = np.sqrt(np.einsum("ri,ri->r", off, off))  # (R,) NaN: unmeasured or no pose
        if not np.any(error > tol / 2):  # two markers' distance is off by at most the sum of their errors
            return fit
        rows = fit.departure + self._fitter.place(fit.pose)
        expected = rows - off  # each row's place by the fit, and its last deviation
        a, b = self._pairs
        stretch = np.abs(
            np.sqrt(np.einsum("pi,pi->p", rows[a] - rows[b], rows[a] - rows[b]))
            - np.sqrt(np.einsum("pi,pi->p", expected[a] - expected[b], expected[a] - expected[b]))
        )
        bad = np.concatenate([self._row_segment[error > tol], self._row_segment[a[stretch > tol]]])
        if not len(bad):
            return fit
        worst = np.zeros(len(self._segments))
        np.maximum.at(worst, self._row_segment, np.nan_to_num(error))
        bad = np.unique(bad)
        changed = False
        for s in bad[np.argsort(-worst[bad], kind="stable")][:SWAP_SEGMENTS]:  # the worst first
            changed |= self._resolve_swap(int(s), point, X, solid, error, source, doubt)
        return self._fit(_at(X, point)) if changed else fit

    def _resolve_swap(
        self,
        s: int,
        point: np.ndarray,
        X: np.ndarray,
        solid: np.ndarray,
        error: np.ndarray,
        source: np.ndarray,
        doubt: np.ndarray,
    ) -> bool:
        """Check segment ``s``'s labels (in question) against every way its markers fit among the points its labels
        hold and those within its markers' gates, and correct them or drop the doubtful ones (:meth:`_check_swaps`;
        ``error`` (R,) mm each row's distance from its place by the fit and its last deviation); whether ``point``
        changed. A label the best way leaves out is wrong when the rigid check would release it (``error`` beyond
        ``rigid_mm``) and the re-identification not take it back (its point beyond ``rigid_mm`` plus twice its
        spread from its place by the best way): a way of three markers holds a marker whose skin moves to less than
        the fit of all does, and a marker seen again after frames unseen is off by its stale deviation. The labels it
        has are one of the ways, and a label is moved only when a way beats them clearly: a malleolus back from a
        dropout, off by its stale deviation, was in every reference triple :func:`.geometry.rigid_matches` tried,
        so that the one way found was cadop's forefoot shifted one place along its line."""
        rows = np.flatnonzero(self._row_segment == s)
        rows = rows[point[self._row_marker[rows]] >= 0]  # its labelled markers
        if len(rows) < 3:
            return False
        members = self._row_marker[rows]
        held = point[members]
        predicted, gate = self._predicted[members], self._gate[members]
        with np.errstate(invalid="ignore"):
            reach = (
                np.nanmin(np.linalg.norm(X[None] - predicted[:, None], axis=2) - gate[:, None], axis=0)
                if np.isfinite(gate).any()
                else np.full(len(X), np.inf)
            )
        near = np.flatnonzero(reach <= 0)
        near = near[np.argsort(reach[near], kind="stable")]
        candidates = np.concatenate([held[held >= 0], near[~np.isin(near, held)]])[:REACQUIRE_POINTS]
        reference = self._reference[rows]
        if _posed(self._pose)[s]:  # with their last deviations, in the segment
            reference = reference + (self._deviation[rows] @ self._pose.R[s].T)
        ways = rigid_matches(reference, X[candidates], self.settings.rigid_mm)
        if not ways:
            return False  # nothing fits: left to the rigid check
        way = [np.where(found >= 0, candidates[np.maximum(found, 0)], -1) for found, _ in ways]
        cost, rms = _way_costs(reference, X, np.array([held, *way]), self.settings.rigid_mm)
        held_cost, order = cost[0], 1 + np.argsort(cost[1:], kind="stable")  # the labels it has, then the ways
        way, cost, rms = [way[i - 1] for i in order], cost[order], rms[order]
        best = way[0]
        moved = (best >= 0) & (best != held)  # labels the best way gives another point
        far = (best < 0) & (error[rows] > self.settings.rigid_mm)
        if far.any():  # ... or leaves out, beyond re-identification
            pose, _ = rigid.fit(reference, np.where((best >= 0)[:, None], X[np.maximum(best, 0)], np.nan)[None])
            away = np.linalg.norm(X[held] - pose.to_gcs(reference[None])[0], axis=1)
            far &= away > self.settings.rigid_mm + 2 * self._spread[rows]
        differs = moved | far
        margin = DOUBT_SIGMAS**2 * max(rms[0], NOISE_FLOOR_MM) ** 2  # in the best way's own RMS error
        if not differs.any() or (moved.any() and held_cost - cost[0] < margin):
            return False  # no way beats the labels it has clearly: an outlier at most, for the rigid check
        self.swaps.detected += 1
        near_ways = [w for w, c in zip(way[1:], cost[1:]) if c - cost[0] < margin]
        noise = max(float(self._spread[rows].max()), NOISE_FLOOR_MM)
        sure = (best >= 0).sum() >= REACQUIRE_MARKERS and solid[best[moved]].all()
        if not near_ways and not far.any() and sure and not _self_similar(reference, held, best, noise):
            point[np.isin(point, best[moved])] = -1  # other labels on those points (another segment's)
            point[members[moved]] = best[moved]
            source[members[moved]] = "corrected"
            self.swaps.corrected += 1
            log.debug(
                "segment %s: labels swapped, corrected: %s",
                self._segments[s],
                ", ".join(self.names[m] for m in members[moved]),
            )
            return True
        unsure = differs | np.any([(w >= 0) & (w != held) for w in near_ways], axis=0) if near_ways else differs
        point[members[unsure]] = -1
        doubt[members[unsure]] = True
        self.swaps.dropped += 1
        log.debug(
            "segment %s: labels swapped, dropped: %s",
            self._segments[s],
            ", ".join(self.names[m] for m in members[unsure]),
        )
        return True

    def _check_rigid(
        self,
        point: np.ndarray,
        X: np.ndarray,
        solid: np.ndarray,
        fit: _Fit,
    ) -> _Fit:
        """Given the ``fit`` (:meth:`_fit`) of ``point``, release from ``point`` (in place), segment by segment and the
        worst first, markers that moved more than ``rigid_mm`` from their place by their segment's fit (and their
        last deviation from it; :data:`TWO_RAYS_FRACTION` of it on a point that is not ``solid`` (N,)), while the
        segment keeps three (of three, :meth:`_odd_one`); fit again after a release. Returns the fit."""
        for _ in range(2):
            off = fit.departure - self._deviation
            held = np.append(solid, True)[point[self._row_marker]]  # (−1, not labelled: the last)
            limit = np.where(held, 1.0, TWO_RAYS_FRACTION) * self.settings.rigid_mm
            error = np.sqrt(np.einsum("ri,ri->r", off, off)) / limit  # (in units of the row's limit)
            bad = error > 1.0  # (NaN: unmeasured, not bad)
            if not bad.any():
                break
            released = False
            for s in np.unique(self._row_segment[bad]):
                mine = self._row_segment == s
                measured = np.flatnonzero(mine & np.isfinite(error))
                if len(measured) > 3:
                    worst = np.flatnonzero(mine)[np.nanargmax(error[mine])]
                elif len(measured) == 3 and (worst := self._odd_one(measured, fit)) is not None:
                    pass  # (three fix the pose however far one is: their distances tell which)
                else:
                    continue
                point[self._row_marker[worst]] = -1
                released = True
            if not released:
                break
            fit = self._fit(_at(X, point))
        return fit

    def _odd_one(self, rows: np.ndarray, fit: _Fit) -> int | None:
        """Of a segment's three measured ``rows`` (3,), the one both of whose distances to the other two are more
        than ``rigid_mm`` off the rigid geometry's (with the last deviations), the third distance within it; None
        when no one is. A segment held by three markers fits them whatever one of them is: a ghost 39 mm from a
        shank marker (cadop walking in, the marker's own point not made) tilted the fit, and kept its label."""
        measured = fit.departure[rows] + self._fitter.place(fit.pose)[rows]
        expected = measured - fit.departure[rows] + self._deviation[rows]
        pairs = np.array([[1, 2], [0, 2], [0, 1]])  # the pair without each row
        stretch = np.abs(
            np.linalg.norm(measured[pairs[:, 0]] - measured[pairs[:, 1]], axis=1)
            - np.linalg.norm(expected[pairs[:, 0]] - expected[pairs[:, 1]], axis=1)
        )  # (3,) the distance of the two rows other than each
        off = stretch > self.settings.rigid_mm
        odd = np.flatnonzero(~off & (off.sum() == 2))
        return int(rows[odd[0]]) if len(odd) else None

    def _release_unconfirmed(self, point: np.ndarray, X: np.ndarray, pose: Pose, solid: np.ndarray) -> None:
        """Release from ``point`` (in place) the markers labelled by their own motion alone, every segment carrying
        them without a pose, after frames unseen, on a point that is not ``solid`` (N,) (seen by fewer than
        :data:`SOLID_CAMERAS`), or on one further from their prediction than half their distance to a neighbour
        (:attr:`_spacing`): nothing but their coasting placed them, and the point may be the neighbour's."""
        posed = np.append(_posed(pose), False)[self._marker_segments]  # (M, k)
        moved = np.linalg.norm(_at(X, point) - self._predicted, axis=1)
        weak = (self.age > 0) | ~np.append(solid, True)[point] | ~(moved <= self._spacing / 2)
        unconfirmed = (point >= 0) & weak & self._on_segment & ~posed.any(axis=1)
        point[unconfirmed] = -1

    def _reidentify(
        self, point: np.ndarray, X: np.ndarray, solid: np.ndarray, pose: Pose, free: np.ndarray, doubt: np.ndarray
    ) -> np.ndarray:
        """Give the unassigned markers of tracked segments, but those in ``doubt`` (M,), the ``free`` points (N,)
        within ``rigid_mm`` (plus twice the spread of their deviation) of their place, :data:`TWO_RAYS_FRACTION` of
        that for a point that is not ``solid`` (N,) (``point`` and ``free`` updated); returns (M,) the markers so
        labelled."""
        expected, spread = self._placed(pose)
        missing = (point < 0) & ~doubt & np.isfinite(expected).all(axis=1)
        gate = np.where(missing, self.settings.rigid_mm + 2 * spread, np.nan)
        found = _assign(np.where(missing[:, None], expected, np.nan), X, gate, free)
        taken = found >= 0
        off = np.linalg.norm(X[np.maximum(found, 0)] - expected, axis=1)  # (called with free points only)
        taken &= solid[np.maximum(found, 0)] | (off <= TWO_RAYS_FRACTION * gate)
        point[taken] = found[taken]
        free[found[taken]] = False
        return taken

    def _reacquire(
        self, point: np.ndarray, X: np.ndarray, pose: Pose, free: np.ndarray, doubt: np.ndarray
    ) -> np.ndarray:
        """Find segments that have no pose (:data:`REACQUIRE_SEGMENTS` of them at most, in turn) among the ``free``
        points (N,) near their last place, by their tracking clusters, together with those of the clusters' markers
        still labelled, which keep their points (``point`` and ``free`` updated), and label their markers but those
        in ``doubt`` (M,); returns (M,) the markers labelled so."""
        taken = np.zeros(len(point), bool)
        if not free.any():
            return taken
        lost = np.flatnonzero(~_posed(pose) & np.isfinite(self._last_origin[:, 0]))
        if len(lost) > REACQUIRE_SEGMENTS:
            lost = np.roll(lost, -(self._reacquire_turn % len(lost)))[:REACQUIRE_SEGMENTS]
            self._reacquire_turn += REACQUIRE_SEGMENTS
        for s in lost:
            rows = np.flatnonzero((self._row_segment == s) & self._tracking_row)
            members = self._row_marker[rows]
            held = point[members] >= 0
            need = REACQUIRE_MARKERS
            if len(rows) < need or self._lined[s]:
                continue  # three markers fit their mirror image too (the other foot): left to the identifier
            distance = np.linalg.norm(X - self._last_origin[s], axis=1)
            near = np.flatnonzero(free & (distance <= self.settings.reacquire_mm))
            near = near[np.argsort(distance[near], kind="stable")[: REACQUIRE_POINTS - held.sum()]]
            if not len(near) or len(near) + held.sum() < need:
                continue
            candidates = np.concatenate([point[members[held]], near])  # the held points first
            tol = self.settings.rigid_mm + 2 * self._spread[rows].max()
            own = np.flatnonzero(held)
            ways = [
                (found, (found >= 0).sum() * rms**2)
                for found, rms in rigid_matches(self._reference[rows], X[candidates], tol)
                if (found >= 0).sum() >= need and not np.any((found[own] >= 0) & (found[own] != np.arange(len(own))))
            ]
            if not ways:
                continue
            found, best = ways[0]
            noise2 = max(float(self._spread[rows].max()), NOISE_FLOOR_MM) ** 2
            if any(np.any(w != found) and sse - best < DOUBT_SIGMAS**2 * noise2 for w, sse in ways[1:]):
                continue  # a cluster that fits about as well another way (symmetric): left unlabelled
            new = ~held & (found >= held.sum()) & ~doubt[members]  # only free points, to lost markers
            point[members[new]] = candidates[found[new]]
            taken[members[new]] = True
            free[candidates[found[new]]] = False
            self.reacquired += 1
        return taken

    def _confidence(self, fit: _Fit) -> np.ndarray:
        """(S,) each segment's confidence in [0, 1]: the fraction of its tracking markers labelled, times
        ``max(0, 1 − rms / rigid_mm)``, rms the RMS distance (mm) of its labelled markers from their places by its
        rigid fit and their last deviations (``fit``'s departures, :meth:`_fit`; the rigid check's measure); 0 without
        a pose. A segment posed with its neighbours' joints (``fit.anchored``) has that times the least
        confidence of the neighbours that pose it: its pose is no surer than theirs."""
        pose, anchored = fit.pose, fit.anchored
        off = fit.departure - self._deviation
        square = np.einsum("ri,ri->r", off, off)
        seen = (square == square).astype(float)  # not NaN
        rms = np.sqrt(self._segment_rows @ np.where(seen > 0, square, 0.0) / np.maximum(self._segment_rows @ seen, 1))
        quality = np.maximum(1.0 - rms / self.settings.rigid_mm, 0.0)
        confidence = np.where(_posed(pose), self._segment_tracking @ seen / self._tracking_rows * quality, 0.0)
        if anchored.any():  # no more than the neighbours whose joints pose it
            held = np.where(_posed(pose) & ~anchored, confidence, 1.0)
            least = np.ones(len(confidence))
            np.minimum.at(least, self._anchor_segment, held[self._anchor_neighbour])
            confidence = np.where(anchored, confidence * least, confidence)
        return confidence

    def _learn(self, fit: _Fit) -> None:
        """Keep each row's deviation from its segment's rigid geometry (R, 3) in ``fit``, and its running RMS spread;
        not from the poses of the segments posed by their neighbours' joints, which fix them only within their
        spread."""
        departure = fit.departure
        seen = np.isfinite(departure).all(axis=1)
        if fit.anchored.any():
            seen &= ~fit.anchored[self._row_segment]
        self._deviation[seen] = departure[seen]
        size2 = (departure[seen] ** 2).sum(axis=1)
        self._spread[seen] = np.sqrt((1 - SPREAD_RATE) * self._spread[seen] ** 2 + SPREAD_RATE * size2)

    def _remember_origins(self) -> None:
        self._last_origin = np.where(_posed(self._pose)[:, None], self._pose.O, self._last_origin)

    # --- state --------------------------------------------------------------------------------------------------

    def _update(self, measured: np.ndarray) -> None:
        """The markers' positions, velocities (mm/frame) and ages after a frame."""
        seen = np.isfinite(measured[:, 0])
        recent = (seen & (self.age <= self.settings.coast_frames))[:, None]
        step = (measured - self.position) / (self.age[:, None] + 1)
        self.velocity = np.where(seen[:, None], np.where(recent, step, 0.0), self.velocity)
        self.position = np.where(seen[:, None], measured, self.position)
        self.age = np.where(seen, 0, np.minimum(self.age + 1, NEVER))

    def _follow(self, points: np.ndarray) -> None:
        """Continue the unlabelled trajectories with the unlabelled ``points`` (K, 3); start new ones."""
        if not len(points) and not len(self._tracks):
            return
        pred = self._tracks + self._track_velocity * (self._track_age[:, None] + 1)
        gate = self.settings.coast_gate_mm + self.settings.coast_growth_mm * self._track_age
        j = _assign(pred, points, gate, np.ones(len(points), bool))
        seen = j >= 0
        new = np.setdiff1d(np.arange(len(points)), j[seen])
        step = (points[j[seen]] - self._tracks[seen]) / (self._track_age[seen, None] + 1)
        self._track_velocity[seen] = step
        self._tracks[seen] = points[j[seen]]
        self._track_age = np.where(seen, 0, self._track_age + 1)
        keep = self._track_age <= self.settings.track_frames
        self._tracks = np.concatenate([self._tracks[keep], points[new]])
        self._track_velocity = np.concatenate([self._track_velocity[keep], np.zeros((len(new), 3))])
        self._track_age = np.concatenate([self._track_age[keep], np.zeros(len(new), int)])


def _posed(pose: Pose) -> np.ndarray:
    """(S,) the segments whose pose is known (a fit that failed is NaN throughout)."""
    return np.isfinite(pose.O[:, 0])


def _three_in_line(reference: np.ndarray, tol_mm: float) -> bool:
    """Whether three of the markers at ``reference`` (k, 3) mm lie on one line: one within ``tol_mm`` of the line
    through two others."""
    for a, b, c in itertools.permutations(range(len(reference)), 3):
        along = rigid.unit(reference[b] - reference[a])
        off = reference[c] - reference[a]
        if np.linalg.norm(off - (off @ along) * along) <= tol_mm:
            return True
    return False


def _self_similar(reference: np.ndarray, held: np.ndarray, way: np.ndarray, noise_mm: float) -> bool:
    """Whether the markers at ``reference`` (k, 3) mm fit themselves relabelled as ``way`` (k,) relabels the points
    ``held`` (k,) (−1: none) among themselves within ``DOUBT_SIGMAS`` times ``noise_mm`` RMS: a segment whose
    geometry a relabelling maps onto itself cannot tell the two (cadop's forefoot of three markers on one line, with
    the heel as far from either end: its ends exchanged fit to 1.3 mm, against 5.4 mm for the CAST thigh plate's
    front and rear markers beside its epicondyle)."""
    moved = (way >= 0) & (way != held)
    if not np.isin(way[moved], held).all():  # (a point new to the segment: no relabelling of its own)
        return False
    found = np.flatnonzero(way >= 0)
    was = np.array([np.flatnonzero(held == way[i])[0] if (held == way[i]).any() else i for i in found])
    _, rms = rigid.fit(reference[found], reference[was][None])
    return bool(rms[0] < DOUBT_SIGMAS * noise_mm)


def _free(point: np.ndarray, n: int) -> np.ndarray:
    """(n,) the points that no label's ``point`` (M,) takes."""
    free = np.ones(n, bool)
    free[point[point >= 0]] = False
    return free


def _at(X: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(M, 3) the points ``point`` (M,) of X, NaN where −1."""
    out = np.full((len(point), 3), np.nan)
    out[point >= 0] = X[point[point >= 0]]
    return out


def _way_costs(
    reference: np.ndarray, X: np.ndarray, ways: np.ndarray, limit_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """How well each way (W, k) of labelling the points X (N, 3) mm with the k markers at ``reference`` (k, 3) mm
    (each marker's point, −1: none) fits: refitted on its points, the worst of them left out while one is more than
    ``limit_mm`` from its place and more than three are left, as the rigid check releases them (a marker seen again
    after frames unseen is off by its stale deviation, and would tilt the fit of the others); (W,) the squared
    errors (mm²) of its markers within ``limit_mm`` of the last fit, plus ``limit_mm``² for each other marker (not
    found, or beyond), so that ways of different markers compare; and (W,) the RMS error (mm) of those within."""
    measured = np.where((ways >= 0)[..., None], X[np.maximum(ways, 0)], np.nan)  # (W, k, 3)
    use = ways >= 0
    while True:
        pose, _ = rigid.fit(reference, np.where(use[..., None], measured, np.nan))
        err2 = np.nan_to_num(((pose.to_gcs(reference[None]) - measured) ** 2).sum(axis=2), nan=np.inf)
        used = np.where(use, err2, -1.0)
        drop = np.flatnonzero((used.max(axis=1) > limit_mm**2) & (use.sum(axis=1) > 3))
        if not len(drop):
            break
        use[drop, used[drop].argmax(axis=1)] = False
    inside = err2 <= limit_mm**2
    within = np.where(inside, err2, 0.0)
    return (
        within.sum(axis=1) + limit_mm**2 * (~inside).sum(axis=1),
        np.sqrt(within.sum(axis=1) / np.maximum(inside.sum(axis=1), 1)),
    )


def _assign(expected: np.ndarray, X: np.ndarray, gate_mm: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(M,) the point of X (N, 3) each expected position (M, 3) takes (−1: none), by the optimal assignment of
    squared distances, a pair allowed within its row's ``gate_mm`` (M,) and to ``usable`` (N,) points."""
    point = np.full(len(expected), -1)
    rows = np.flatnonzero(np.isfinite(expected).all(axis=1) & np.isfinite(gate_mm))
    cols = np.flatnonzero(usable)
    if not len(rows) or not len(cols):
        return point
    d2 = ((expected[rows, None, :] - X[None, cols, :]) ** 2).sum(axis=2)
    d2 = np.where(d2 <= gate_mm[rows, None] ** 2, d2, _UNMATCHED)
    r, c = linear_sum_assignment(d2)
    ok = d2[r, c] < _UNMATCHED
    point[rows[r[ok]]] = cols[c[ok]]
    return point
