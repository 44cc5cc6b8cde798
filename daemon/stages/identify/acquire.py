"""Identification in any posture from a subject's own marker geometry: unlabelled 3-D points → labels, with no
assumption about posture, heading or where the subject is (issue 22). For a subject walking in, a trial that
starts mid-stride, and after a loss.

The subject file holds each segment's markers in the segment's LCS (:mod:`mocapd.daemon.stages.model.subject`), so the
distances between the markers of one segment are known, and hardly change as the subject moves.

1. **Each segment on its own.** Every way the segment's markers fit among the points within ``tol_mm``
   (:func:`.geometry.rigid_matches`: three points whose distances are those of three of its markers fix a rigid
   motion, which places the rest), with the most markers found, three at least; each way refitted on all its
   markers (:func:`mocapd.daemon.stages.model.rigid.fit`), which gives the segment's pose. Its cost is its squared fit
   errors in units of ``sigma_mm``, plus ``MISSING_SIGMAS``² for each of its markers not found. The ways that find
   fewer markers are kept too when none of their points is one of the others' (:func:`_elsewhere`: the left foot's
   geometry fits the right foot's markers better than its own seen in part). A segment found with fewer than
   ``SUPPORTED_MARKERS`` markers is also posed with its neighbours' joints (:meth:`SubjectIdentifier._anchored`):
   two of its markers and, for the root, its children's origins (a pelvis whose PSIS no two cameras see: its two
   ASIS and the thighs' hip centres fix it, and left from right), for another segment, its origin where its parent's
   ways place it (a forefoot of three markers on one line, which fix no pose alone), :data:`ANCHORED_POINTS` points
   in all.
2. **The segments together.** The marker set's joints make a tree (the pelvis at its root). Each joint ties the
   distal segment's origin (its LCS origin: the hip centre for a thigh, the knee for a shank, the ankle for a foot)
   to a point fixed in the proximal segment: Bell's hip centre of the pelvis on the thigh's side (so left and right
   come from the pelvis), the midpoint of the epicondyles in the thigh, of the malleoli in the shank. A pair of ways
   costs the squared distance between the two in units of ``joint_mm``, and is impossible beyond ``JOINT_GATE`` of
   them, when the child is turned from its standing orientation relative to the parent by more than
   :data:`MAX_TURN_DEG` (a forefoot on one line with its ends exchanged, turned half round), or when the two segments
   give a marker they share different points. Each segment may also be left unfound (the cost of all its markers
   missing). The cheapest choice of one way per segment is found exactly on the tree (min-sum, an upward and a
   downward pass), with each way's min-marginal: the cost of the best choice that uses it.
3. **Doubt.** A segment is labelled only when the chain from the root to it is found, each segment agreeing with its
   parent at their joint (the root: with ``SUPPORTED_MARKERS`` markers, or a child agreeing; a way posed with a
   neighbour's joints stands on that neighbour alone: the root's on every child found with ``SUPPORTED_MARKERS`` of
   its own, another's on such a parent): left and right come from the pelvis — a flat cluster's mirror image fits it
   as well as the cluster, so a right thigh fits the left thigh's plate — and three points alone fit a small
   segment's distances by chance too often. A marker is left unlabelled, and named in doubt, when a way of its
   segment that gives it another point costs less than ``DOUBT_SIGMAS``² more than the best: a symmetric cluster, a
   segment of mirror-image geometry whose side the chain cannot tell. A point that two segments' ways give to
   different markers is left unlabelled as well.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging

import numpy as np

from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.geometry import first_rows, nearest, rigid_matches
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.subject import Subject

from . import atlas
from .joints import anchored_fit, joint_tree, joint_weight

log = logging.getLogger(__name__)

TOL_MM = 12.0
"""How far a walking subject's inter-marker distances and marker places may be from the subject file's (skin
moves over the bone; the static trial's markers are averaged)."""
SIGMA_MM = 4.0
"""The spread of a marker about its segment's rigid geometry, in which fit errors are counted."""
JOINT_MM = 20.0
"""The spread of a joint: how far a distal segment's origin may be from its place in the proximal segment."""
JOINT_GATE = 4.0
"""Beyond this many ``JOINT_MM``, two segments' ways cannot go together."""
MISSING_SIGMAS = 3.0
"""The cost of a marker not found, in σ: what a found marker may cost at most (a point so far off is no match)."""
DOUBT_SIGMAS = 3.0
"""A way that costs less than this (in σ, as a root sum of squares) more than the best leaves the markers it
disagrees on in doubt."""
SUPPORTED_MARKERS = 4
"""A segment found with fewer markers than this is labelled only when a neighbour found with it agrees at their
joint."""
REFERENCE_TRIPLES = 10
"""Triples of a segment's markers tried (the least slender): more than the tracker's, so that a segment is found
with some of its markers hidden."""
MAX_TURN_DEG = 150.0
"""Two neighbouring segments' ways go together only when the child is turned from its standing orientation relative
to the parent (the atlas's) by at most this: a knee flexes by 140° at most, a forefoot of three markers on one line
with its ends exchanged is turned half round (168-180°, cadop's step descent; its own feet 18-54°)."""
ANCHORED_POINTS = 4
"""A way posed with its neighbours' joints (:meth:`SubjectIdentifier._anchored`) has this many points, its markers
found and the joints together: two markers and one joint fit the segment shifted along their line (cadop's
forefoot, seen as its toe and first metatarsal, fitted one place over, the ankle 30 mm off, within its spread), a
pelvis's two ASIS and its two hip centres do not."""
MAX_WAYS = 12
"""Ways kept per segment (the cheapest): a segment of few markers among many points fits many triples by chance."""


@dataclasses.dataclass(frozen=True, eq=False)
class Identification:
    """The labels of one frame. ``names`` (M,) the marker set's markers; ``point`` (M,) each marker's point among the
    points given (−1: not labelled); ``in_doubt`` the markers left unlabelled because another labelling is nearly as
    good; ``segments`` the segments found; ``cost`` the best total cost (σ²)."""

    names: tuple[str, ...]
    point: np.ndarray
    in_doubt: tuple[str, ...]
    segments: tuple[str, ...]
    cost: float

    def positions(self, points_mm: np.ndarray) -> np.ndarray:
        """(M, 3) mm: each marker's point among ``points_mm`` (N, 3), NaN where not labelled."""
        out = np.full((len(self.names), 3), np.nan)
        out[self.point >= 0] = np.asarray(points_mm)[self.point[self.point >= 0]]
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class _Ways:
    """A segment's candidate ways: ``point`` (W, k) each marker's point (−1: none), ``cost`` (W,) σ², ``origin``
    (W, 3) mm the segment's LCS origin in the GCS and ``R`` (W, 3, 3). The last way is "not found"."""

    point: np.ndarray
    cost: np.ndarray
    origin: np.ndarray
    R: np.ndarray
    placed: np.ndarray
    """(W, k, 3) mm: where each way puts each of the segment's markers."""
    anchored: np.ndarray
    """(W,) bool: the ways posed with a neighbour's joint (:meth:`SubjectIdentifier._anchored`)."""


class SubjectIdentifier:
    """``process(points_mm (N, 3)) -> Identification`` from ``subject``'s marker geometry (module docstring)."""

    def __init__(
        self,
        markerset: MarkerSet,
        subject: Subject,
        *,
        tol_mm: float = TOL_MM,
        sigma_mm: float = SIGMA_MM,
        joint_mm: float = JOINT_MM,
        max_turn_deg: float = MAX_TURN_DEG,
        in_part: bool = True,
    ):
        subject.check(markerset, "subject")
        self.markerset, self.subject = markerset, subject
        self.tol_mm, self.sigma_mm, self.joint_mm = tol_mm, sigma_mm, joint_mm
        self.max_turn_deg = max_turn_deg
        self.in_part = in_part
        """Whether segments seen in part are sought as well (module docstring, 1.): posed with their neighbours'
        joints, and by ways of fewer markers elsewhere (:func:`_elsewhere`)."""
        names = markerset.names
        self.segments = [s for s in markerset.order() if s in subject.segments]
        self._markers = {s: np.array([names.index(m) for m in subject.segments[s].markers_mm]) for s in self.segments}
        self._reference = {
            s: np.array(list(subject.segments[s].markers_mm.values()), dtype=float) for s in self.segments
        }
        self._tracking = {
            s: np.array([m in subject.segments[s].tracking for m in subject.segments[s].markers_mm])
            for s in self.segments
        }
        """Per segment, which of its markers are its tracking markers: those worn in dynamic trials, whose
        triples find it (a medial marker of the static trial is often off)."""
        self._parent = joint_tree(markerset, subject)
        """Distal segment → (proximal segment, the distal origin's place in the proximal LCS, mm)."""
        self._children = {s: [c for c, (p, _) in self._parent.items() if p == s] for s in self.segments}
        self._roots = [s for s in self.segments if s not in self._parent]
        order = list(self._roots)
        for s in order:  # breadth first: parents before children
            order += [c for c in self._children[s] if c not in order]
        self.segments = order + [s for s in self.segments if s not in order]  # (a cycle: no joint tie)
        poses = markerset.build(atlas.template(markerset)[0][None])  # the standing pose of the atlas
        self._neutral = {c: poses[c].R[0] @ poses[p].R[0].T for c, p in self.parents.items()}
        """(3, 3) per child: its standing rotation relative to its parent (parent LCS → child LCS; NaN where the
        atlas cannot build the two)."""

    @property
    def parents(self) -> dict[str, str]:
        """Each segment's parent on the joint tree (the root has none)."""
        return {c: p for c, (p, _) in self._parent.items()}

    # --- one frame ------------------------------------------------------------------------------------------------

    def process(self, points_mm: np.ndarray) -> Identification:
        """Label the points (N, 3) mm (NaN rows are ignored); the labels index ``points_mm``."""
        points = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        rows = np.flatnonzero(np.isfinite(points).all(axis=1))
        names = self.markerset.names
        if not len(rows):  # (a frame set in which no two cameras saw a marker)
            return Identification(names, np.full(len(names), -1), (), (), 0.0)
        X = points[rows]
        D = np.linalg.norm(X[:, None] - X[None], axis=2)
        ways = {s: self._ways(s, X, D) for s in self.segments}
        for s in self.segments:  # parents before children: the root with its children's joints, then the others
            if self.in_part and (ways[s].point[0] >= 0).sum() < SUPPORTED_MARKERS:
                ways[s] = self._with_anchored(s, ways, X, D)
        pair = {c: self._pair(p, c, place, ways, X) for c, (p, place) in self._parent.items()}
        up = {}
        for s in reversed(self.segments):  # children before parents
            up[s] = ways[s].cost + sum(np.min(pair[c] + up[c][None, :], axis=1) for c in self._children[s])
        down = {s: np.zeros(len(ways[s].cost)) for s in self._roots}
        for s in self.segments:  # parents before children
            for c in self._children[s]:
                rest = up[s] - np.min(pair[c] + up[c][None, :], axis=1) + down[s]  # s's side without c
                down[c] = np.min(rest[:, None] + pair[c], axis=0)
        point = np.full(len(names), -1)
        doubt = np.zeros(len(names), bool)
        clash = np.zeros(len(names), bool)
        found, total = [], 0.0
        best = {s: int(np.argmin(up[s] + down[s])) for s in self.segments}
        count = {s: int((ways[s].point[best[s]] >= 0).sum()) for s in self.segments}
        joined = {s: False for s in self.segments}
        for c, (p, _) in self._parent.items():
            if count[c] and count[p] and np.isfinite(pair[c][best[p], best[c]]):
                joined[c] = joined[p] = True
        anchored = {s: bool(ways[s].anchored[best[s]]) for s in self.segments}
        supported = {s: count[s] >= SUPPORTED_MARKERS and not anchored[s] for s in self.segments}
        accepted = {}
        for s in self.segments:  # parents before children
            if s in self._roots and anchored[s]:  # posed by its children's joints: it stands on them alone
                accepted[s] = all(supported[c] and joined[c] for c in self._children[s])
            elif s in self._roots:
                accepted[s] = count[s] >= SUPPORTED_MARKERS or joined[s]
            else:
                parent = self._parent[s][0]
                accepted[s] = accepted[parent] and joined[s] and count[s] > 0 and (supported[parent] or not anchored[s])
        for s in self.segments:
            marginal = up[s] + down[s]
            if s in self._roots:
                total += float(marginal[best[s]])
            if not accepted[s]:
                continue
            chosen = ways[s].point[best[s]]
            close = marginal - marginal[best[s]] < DOUBT_SIGMAS**2
            close[best[s]] = False
            other = ways[s].point[close]  # (a way that finds fewer markers is no other point)
            differs = ((other >= 0) & (other != chosen[None, :])).any(axis=0)
            members = self._markers[s]
            doubt[members[differs & (chosen >= 0)]] = True
            if (chosen >= 0).any():
                found.append(s)
            for m, p in zip(members, chosen):
                if p < 0:
                    continue
                if point[m] >= 0 and point[m] != p:
                    clash[m] = True
                point[m] = p
        point[doubt | clash] = -1
        taken = point[point >= 0]
        shared = np.flatnonzero(np.bincount(taken, minlength=len(X)) > 1)  # one point, two markers
        point[np.isin(point, shared)] = -1
        in_doubt = tuple(n for n, d in zip(names, doubt | clash) if d)
        if in_doubt:
            log.debug("identification: in doubt: %s", ", ".join(in_doubt))
        return Identification(
            names, np.where(point >= 0, rows[np.maximum(point, 0)], -1), in_doubt, tuple(found), total
        )

    def _ways(self, segment: str, X: np.ndarray, D: np.ndarray) -> _Ways:
        """The segment's candidate ways among the points X (N, 3) (their distances D (N, N) mm) by its own markers'
        geometry, the cheapest :data:`MAX_WAYS`, then "not found"."""
        ref, tracking = self._reference[segment], self._tracking[segment]
        k = len(ref)
        ways = []
        for use in (tracking, np.ones(k, bool)) if not tracking.all() else (tracking,):
            least = 3 if self.in_part else None
            matches = rigid_matches(
                ref[use], X, self.tol_mm, reference_triples=REFERENCE_TRIPLES, distances=D, least=least
            )
            for found in _elsewhere([found for found, _ in matches], len(X)):
                # by the tracking markers (worn in dynamic trials), and by all (a tracking marker hidden)
                way = np.full(k, -1)
                way[use] = found
                ways.append(way)
        point = np.array(ways, dtype=int).reshape(-1, k)
        point = point[first_rows(point)]  # (W, k)
        measured = np.where((point >= 0)[..., None], X[np.maximum(point, 0)], np.nan)
        pose, _ = rigid.fit(ref, measured)
        return self._select(segment, X, pose, point, np.zeros(len(point), bool))

    def _select(self, segment: str, X: np.ndarray, pose: rigid.Pose, point: np.ndarray, anchored: np.ndarray) -> _Ways:
        """Candidate ways of the segment (W poses, ``point`` (W, k) the points they were found by, −1 elsewhere,
        ``anchored`` (W,)) costed: every marker not found takes its nearest point within ``MISSING_SIGMAS`` σ of its
        place; the cheapest :data:`MAX_WAYS`, then "not found"."""
        ref = self._reference[segment]
        k = len(ref)
        missing = MISSING_SIGMAS**2
        placed, point, err2 = self._completed(ref, X, pose, point)
        cost = np.where(point >= 0, err2, missing).sum(axis=1)
        cost = np.where(pose.valid, cost, np.inf)
        keep = np.argsort(cost, kind="stable")[:MAX_WAYS]
        keep = keep[np.isfinite(cost[keep])]
        return _Ways(
            np.concatenate([point[keep], np.full((1, k), -1)]),
            np.concatenate([cost[keep], [k * missing]]),
            np.concatenate([pose.O[keep], np.full((1, 3), np.nan)]),
            np.concatenate([pose.R[keep], np.full((1, 3, 3), np.nan)]),
            np.concatenate([placed[keep], np.full((1, k, 3), np.nan)]),
            np.concatenate([anchored[keep], [False]]),
        )

    def _completed(
        self, ref: np.ndarray, X: np.ndarray, pose: rigid.Pose, point: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each of W ways (``pose``, ``point`` (W, k)) with its markers ``ref`` (k, 3) placed (W, k, 3) mm, those
        not found given their nearest point, and (W, k) every marker's squared error in σ²; a marker further than
        ``MISSING_SIGMAS`` σ from its place is not found (−1)."""
        placed = pose.to_gcs(ref[None])  # (W, k, 3)
        point = np.where(point >= 0, point, nearest(placed.reshape(-1, 3), X)[1].reshape(point.shape))
        err2 = ((placed - X[point]) ** 2).sum(axis=2) / self.sigma_mm**2
        return placed, np.where(err2 <= MISSING_SIGMAS**2, point, -1), err2

    def _with_anchored(self, segment: str, ways: dict[str, _Ways], X: np.ndarray, D: np.ndarray) -> _Ways:
        """The segment's ways, and those it has with its neighbours' joints (:meth:`_anchored`): the root's with
        its children's origins, a child's with its origin where its parent's ways place it."""
        own = ways[segment]
        if segment in self._parent:
            parent, place = self._parent[segment]
            p = ways[parent]
            anchors = (np.einsum("j,wjk->wk", place, p.R[:-1]) + p.origin[:-1])[:, None]  # (Wp, 1, 3)
            local = np.zeros((1, 3))
        else:
            children = self._children[segment]
            if not children:
                return own
            local = np.array([self._parent[c][1] for c in children])
            combos = np.array(list(itertools.product(*[range(len(ways[c].cost)) for c in children])))
            anchors = np.stack([ways[c].origin[combos[:, n]] for n, c in enumerate(children)], axis=1)  # (A, n, 3)
            anchors = anchors[np.isfinite(anchors[..., 0]).any(axis=1)]
        pose, point = self._anchored(segment, anchors, local, X, D)
        both = np.concatenate([own.point[:-1], point])
        return self._select(
            segment,
            X,
            rigid.Pose(np.concatenate([own.R[:-1], pose.R]), np.concatenate([own.origin[:-1], pose.O])),
            both,
            np.concatenate([own.anchored[:-1], np.ones(len(point), bool)]),
        )

    def _anchored(
        self, segment: str, anchors: np.ndarray, local: np.ndarray, X: np.ndarray, D: np.ndarray
    ) -> tuple[rigid.Pose, np.ndarray]:
        """Ways of the segment posed by two of its markers and a neighbour's joint: ``anchors`` (A, n, 3) mm, A
        choices of n points in the GCS (NaN: none), whose places in the segment's LCS are ``local`` (n, 3) mm (a
        segment whose markers seen are on one line, as a forefoot, or too few, as a pelvis whose PSIS are hidden).
        Two points as far apart as two of its markers, each as far from the anchors as that marker's place is from
        theirs (within ``tol_mm`` + 2 ``joint_mm``), with the anchors fix a pose (a proper rotation: the side comes
        from the joint); every marker then takes its nearest point, and the pose is fitted again on the markers
        found and the anchors, weighted as their spreads (σ and ``joint_mm``). Returns the H poses and (H, k) the
        points of the markers found."""
        ref = self._reference[segment]
        k = len(ref)
        a, b = np.triu_indices(k, 1)
        far = D.copy()
        np.fill_diagonal(far, np.inf)
        t, i, j = np.nonzero(np.abs(far[None] - np.linalg.norm(ref[a] - ref[b], axis=1)[:, None, None]) <= self.tol_mm)
        reach = np.linalg.norm(X[None, None] - anchors[:, :, None], axis=3)  # (A, n, N)
        expect = np.linalg.norm(ref[None] - local[:, None], axis=2)  # (n, k)
        slack = self.tol_mm + 2 * self.joint_mm
        with np.errstate(invalid="ignore"):
            near = (np.abs(reach[:, :, i] - expect[:, a[t]]) <= slack) & (
                np.abs(reach[:, :, j] - expect[:, b[t]]) <= slack
            )
        near |= ~np.isfinite(anchors[..., :1])  # (A, n, P): an anchor absent constrains nothing
        h, q = np.nonzero(near.all(axis=1))  # (H,) anchor choice and point pair
        point = np.full((len(h), k), -1)
        point[np.arange(len(h)), a[t[q]]] = i[q]
        point[np.arange(len(h)), b[t[q]]] = j[q]
        pose = self._anchored_fit(ref, local, X, point, anchors[h])
        _, point, _ = self._completed(ref, X, pose, point)
        enough = (point >= 0).sum(axis=1) + np.isfinite(anchors[h, :, 0]).sum(axis=1) >= ANCHORED_POINTS
        point, h = point[enough], h[enough]
        return self._anchored_fit(ref, local, X, point, anchors[h]), point

    def _anchored_fit(
        self, ref: np.ndarray, local: np.ndarray, X: np.ndarray, point: np.ndarray, anchors: np.ndarray
    ) -> rigid.Pose:
        """H poses fitted on the markers ``ref`` (k, 3) at their points (``point`` (H, k), −1: none) and the
        ``anchors`` (H, n, 3) at ``local`` (n, 3), each marker weighted (joint_mm / σ)² times an anchor (as
        repeated rows)."""
        measured = np.where((point >= 0)[..., None], X[np.maximum(point, 0)], np.nan)
        return anchored_fit(ref, local, measured, anchors, joint_weight(self.joint_mm, self.sigma_mm))

    def _pair(self, proximal: str, distal: str, place: np.ndarray, ways: dict[str, _Ways], X: np.ndarray) -> np.ndarray:
        """(Wp, Wd) the joint's cost of each pair of ways (σ²; inf: impossible); "not found" pairs with anything at
        no cost. A marker the two segments share must be on one point by both, and where one gives it a point the
        other places it near, counted as the joint is (a flat cluster's mirror image, on the other leg, places it
        elsewhere)."""
        p, d = ways[proximal], ways[distal]
        at = np.einsum("j,wjk->wk", place, p.R) + p.origin  # (Wp, 3) Rᵀ place + O
        gap2 = ((at[:, None, :] - d.origin[None, :, :]) ** 2).sum(axis=2) / self.joint_mm**2
        cost = np.where(gap2 <= JOINT_GATE**2, gap2, np.inf)
        pm, dm = self._markers[proximal], self._markers[distal]
        for i, j in zip(*np.nonzero(pm[:, None] == dm[None, :])):  # markers the two segments share
            a, b = p.point[:, i][:, None], d.point[:, j][None, :]
            cost = np.where((a >= 0) & (b >= 0) & (a != b), np.inf, cost)
            for got, placed in ((a, d.placed[None, :, j]), (b, p.placed[:, None, i])):  # (Wp, Wd) each
                off2 = np.nan_to_num(((X[np.maximum(got, 0)] - placed) ** 2).sum(axis=2)) / self.joint_mm**2
                off2 = np.where(got >= 0, off2, 0.0)  # one way's point, where the other places it
                cost = np.where(off2 <= JOINT_GATE**2, cost + off2, np.inf)
        relative = d.R[None] @ np.swapaxes(p.R, 1, 2)[:, None] @ self._neutral[distal].T
        cos = np.clip((np.trace(relative, axis1=2, axis2=3) - 1) / 2, -1.0, 1.0)  # (Wp, Wd)
        cost = np.where(cos < np.cos(np.radians(self.max_turn_deg)), np.inf, cost)  # (NaN: no test)
        cost[-1, :] = 0.0
        cost[:, -1] = 0.0
        return cost


def _elsewhere(matches: list[np.ndarray], n: int) -> np.ndarray:
    """Of a segment's matches (each (k,) its markers' points among n, −1: none; the most markers first), (W, k) those
    that find
    the most markers, and those that find fewer on none of their points: a segment's geometry may fit another
    segment's markers with more of its own than it finds of itself (the left foot's, a mirror image of a nearly flat
    foot, fits the right foot's four markers, and hid its own three with its malleolus off: cadop's step descent),
    while fewer of the same points are the same segment turned to fit a part of it."""
    if not matches:
        return np.zeros((0, 0), int)
    found = np.array(matches)
    count = (found >= 0).sum(axis=1)
    top = count == count[0]
    taken = np.zeros(n + 1, bool)  # (the last: −1, no point)
    taken[found[top]] = True
    taken[-1] = False
    return found[top | ~taken[found].any(axis=1)]
