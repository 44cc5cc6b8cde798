"""Identification in any posture from a subject's own marker geometry: unlabelled 3-D points → labels, with no
assumption about posture, heading or where the subject is (issue 22). For a subject walking in, a trial that
starts mid-stride, and after a loss.

The subject file holds each segment's markers in the segment's LCS (:mod:`mocapd.daemon.stages.model.subject`), so the
distances between the markers of one segment are known, and hardly change as the subject moves.

1. **Each segment on its own.** Every way the segment's markers fit among the points within ``tol_mm``
   (:func:`.geometry.rigid_matches`: three points whose distances are those of three of its markers fix a rigid
   motion, which places the rest), with the most markers found, three at least; each way refitted on all its
   markers (:func:`mocapd.daemon.stages.model.rigid.fit`), which gives the segment's pose. Its cost is its squared fit
   errors in units of ``sigma_mm``, plus ``MISSING_SIGMAS``² for each of its markers not found.
2. **The segments together.** The marker set's joints make a tree (the pelvis at its root). Each joint ties the
   distal segment's origin (its LCS origin: the hip centre for a thigh, the knee for a shank, the ankle for a foot)
   to a point fixed in the proximal segment: Bell's hip centre of the pelvis on the thigh's side (so left and right
   come from the pelvis), the midpoint of the epicondyles in the thigh, of the malleoli in the shank. A pair of
   ways costs the squared distance between the two in units of ``joint_mm``, and is impossible beyond
   ``JOINT_GATE`` of them, or when the two segments give a marker they share different points. Each segment may
   also be left unfound (the cost of all its markers missing). The cheapest choice of one way per segment is found
   exactly on the tree (min-sum, an upward and a downward pass), with each way's min-marginal: the cost of the best
   choice that uses it.
3. **Doubt.** A segment is labelled only when the chain from the root to it is found, each segment agreeing with
   its parent at their joint (the root: with ``SUPPORTED_MARKERS`` markers, or a child agreeing): left and right
   come from the pelvis — a flat cluster's mirror image fits it as well as the cluster, so a right thigh fits the
   left thigh's plate — and three points alone fit a small segment's distances by chance too often. A marker is
   left unlabelled, and named in doubt, when a way of its segment that gives it another point costs less than
   ``DOUBT_SIGMAS``² more than the best: a symmetric cluster, a segment of mirror-image geometry whose side the
   chain cannot tell. A point that two segments' ways give to different markers is left unlabelled as well.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.model.geometry import rigid_matches
from mocapd.daemon.stages.model.markerset import MarkerSet
from mocapd.daemon.stages.model.segments import BELL_HIP_CENTRE, side_sign
from mocapd.daemon.stages.model.subject import Subject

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
    ):
        subject.check(markerset, "subject")
        self.markerset, self.subject = markerset, subject
        self.tol_mm, self.sigma_mm, self.joint_mm = tol_mm, sigma_mm, joint_mm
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
        self._parent: dict[str, tuple[str, np.ndarray]] = {}
        """Distal segment → (proximal segment, the distal origin's place in the proximal LCS, mm)."""
        for joint in markerset.joints.values():
            place = self._joint_place(joint.proximal, joint.distal)
            if place is not None and joint.distal not in self._parent:
                self._parent[joint.distal] = (joint.proximal, place)
        self._children = {s: [c for c, (p, _) in self._parent.items() if p == s] for s in self.segments}
        self._roots = [s for s in self.segments if s not in self._parent]
        order = list(self._roots)
        for s in order:  # breadth first: parents before children
            order += [c for c in self._children[s] if c not in order]
        self.segments = order + [s for s in self.segments if s not in order]  # (a cycle: no joint tie)

    @property
    def parents(self) -> dict[str, str]:
        """Each segment's parent on the joint tree (the root has none)."""
        return {c: p for c, (p, _) in self._parent.items()}

    def _joint_place(self, proximal: str, distal: str) -> np.ndarray | None:
        """Where the distal segment's origin sits in the proximal segment's LCS (mm), or None when the subject does
        not tell."""
        seg, prox = self.markerset.segments[distal], self.markerset.segments[proximal]
        local = self.subject.segments[proximal].markers_mm
        if seg.builder == "thigh" and prox.builder == "pelvis":
            ra, la = prox.landmarks["right_asis"], prox.landmarks["left_asis"]
            if ra not in local or la not in local:
                return None
            width = np.linalg.norm(np.subtract(local[ra], local[la]))
            mid = 0.5 * (np.array(local[ra]) + np.array(local[la]))  # the pelvis's origin (≈ 0)
            return mid + width * BELL_HIP_CENTRE * np.array([side_sign(seg.side), 1.0, 1.0])
        roles = {
            "shank": ("lateral_epicondyle", "medial_epicondyle"),
            "foot": ("lateral_malleolus", "medial_malleolus"),
        }.get(seg.builder)
        if roles is None:
            return None
        ends = [seg.landmarks[r] for r in roles]
        if not all(e in local for e in ends):
            return None
        return np.mean([local[e] for e in ends], axis=0)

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
        accepted = {}
        for s in self.segments:  # parents before children
            if s in self._roots:
                accepted[s] = count[s] >= SUPPORTED_MARKERS or joined[s]
            else:
                accepted[s] = accepted[self._parent[s][0]] and joined[s] and count[s] > 0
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
        """The segment's candidate ways among the points X (N, 3) (their distances D (N, N) mm), the cheapest
        :data:`MAX_WAYS`, then "not found"."""
        ref, tracking = self._reference[segment], self._tracking[segment]
        k = len(ref)
        missing = MISSING_SIGMAS**2
        nothing = (
            np.full((1, k), -1),
            np.array([k * missing]),
            np.full((1, 3), np.nan),
            np.full((1, 3, 3), np.nan),
            np.full((1, k, 3), np.nan),
        )
        ways = []
        for use in (tracking, np.ones(k, bool)) if not tracking.all() else (tracking,):
            for found, _ in rigid_matches(ref[use], X, self.tol_mm, reference_triples=REFERENCE_TRIPLES, distances=D):
                # by the tracking markers (worn in dynamic trials), and by all (a tracking marker hidden)
                way = np.full(k, -1)
                way[use] = found
                ways.append(way)
        if not ways:
            return _Ways(*nothing)
        point = np.unique(np.array(ways), axis=0)  # (W, k)
        measured = np.where((point >= 0)[..., None], X[np.maximum(point, 0)], np.nan)
        pose, _ = rigid.fit(ref, measured)
        placed = pose.to_gcs(ref[None])  # (W, k, 3)
        d2 = ((placed[:, :, None, :] - X[None, None]) ** 2).sum(axis=3)  # (W, k, N)
        nearest = d2.argmin(axis=2)  # the other markers: nearest points
        point = np.where(point >= 0, point, nearest)
        measured = X[point]
        err2 = ((placed - measured) ** 2).sum(axis=2) / self.sigma_mm**2
        point = np.where(err2 <= missing, point, -1)  # too far off its place: not it
        cost = np.where(point >= 0, err2, missing).sum(axis=1)
        cost = np.where(pose.valid, cost, np.inf)
        keep = np.argsort(cost, kind="stable")[:MAX_WAYS]
        keep = keep[np.isfinite(cost[keep])]
        return _Ways(
            np.concatenate([point[keep], nothing[0]]),
            np.concatenate([cost[keep], nothing[1]]),
            np.concatenate([pose.O[keep], nothing[2]]),
            np.concatenate([pose.R[keep], nothing[3]]),
            np.concatenate([placed[keep], nothing[4]]),
        )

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
        cost[-1, :] = 0.0
        cost[:, -1] = 0.0
        return cost
