"""Automatic labelling of the static pose: unlabelled 3-D points of a subject standing in the standard pose → the
marker set's labels, with the markers in doubt named. No hand labelling.

The marker set's geometry is a template of where its markers sit on a standing person, each with how far a
person's marker may be from there, σ (:mod:`.atlas`: its rigid clusters' ``position_mm``, its landmarks' roles, the
names of usual landmarks). The points are labelled by fitting that template to them, coarse to fine:

1. **The whole body** — scale from the height of the highest markers (the pelvis), then, for each of eight
   headings, the template is turned, centred on the points and fitted to them by alternating an optimal assignment
   (:func:`scipy.optimize.linear_sum_assignment`, gated at ``gate_mm``) with a similarity transform (heading,
   scale, shift) of the matched pairs. Left/right and up/down order, and the heading, come from this stage: the
   heading with the smallest matching cost wins.
2. **Each segment** — each segment's template markers are moved by the rigid fit of those already matched
   (:func:`mocapd.daemon.stages.model.rigid.fit`), which places the segment's other markers and absorbs the subject's
   proportions; a marker carried by two segments is placed by the one whose origin it is nearest (a knee marker
   by the shank). A segment whose tracking markers all have ``position_mm`` (a rigid cluster) is found whole among
   the points by :func:`.geometry.rigid_matches` instead, so that its inter-marker distances decide, and its
   markers' σ drops to ``cluster_mm``. A cluster that fits its points more than one way (a symmetric plate: a half
   turn exchanges its markers) is told apart by the whole-body fit of stage 1 alone, which no choice of the cluster
   has moved: the way closest to it (in σ) is taken, and the markers the others put elsewhere are in doubt unless
   it wins by ``doubt_sigmas``² or more. A segment that cannot be fitted moves with the markers it shares with
   fitted ones. Then the assignment runs again on distances in units of σ, gated at ``gate_sigmas``. Three rounds;
   markers still unmatched then take the points left over, at the whole-body gate.
3. **Doubt** — a labelling is in doubt when exchanging two markers' points, giving a marker a point left
   unlabelled, or giving a marker's point to a marker not found instead, costs less than ``doubt_sigmas``²
   (squared distances in units of σ). Markers the atlas cannot place
   (no position, role or known name) are in doubt when their segment has another such marker. The markers of a
   cluster in doubt are left unlabelled (``point`` −1, named in ``in_doubt`` and not in ``missing``): a swap on a
   cluster turns its segment's pose half round without a trace.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from scipy.optimize import linear_sum_assignment

from mocapd.daemon.core.config import LabellingConfig
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.stages.model.geometry import GroupFit, rigid_matches
from mocapd.daemon.stages.model.markerset import MarkerSet

from . import atlas

log = logging.getLogger(__name__)

HEADINGS = 8
"""Headings tried for the subject, evenly around the vertical."""
ROUNDS = 3
"""Rounds of each fitting stage."""
_UNMATCHED = 1e12
"""Assignment cost of a pair beyond the gate (such pairs are then dropped)."""


@dataclasses.dataclass(frozen=True, eq=False)
class StaticLabels:
    """The labels of one static frame. ``names`` (M,) the marker set's markers; ``point`` (M,) the index of each
    marker's point (−1: not found); ``expected_mm`` (M, 3) where the fitted template puts every marker (found or
    not: a prediction for the missing ones, NaN where it cannot tell); ``error_mm`` (M,) distance from each found
    marker's point to its place; ``in_doubt`` and ``missing`` name the markers in doubt and those not found;
    ``heading_deg`` the subject's heading (0: facing +Y, positive counter-clockwise)."""

    names: tuple[str, ...]
    point: np.ndarray
    expected_mm: np.ndarray
    error_mm: np.ndarray
    in_doubt: tuple[str, ...]
    missing: tuple[str, ...]
    heading_deg: float

    @property
    def unambiguous(self) -> bool:
        return not self.in_doubt

    def positions(self, points_mm: np.ndarray) -> np.ndarray:
        """(M, 3) mm: each marker's point among ``points_mm`` (N, 3), NaN where not found."""
        out = np.full((len(self.names), 3), np.nan)
        out[self.point >= 0] = np.asarray(points_mm)[self.point[self.point >= 0]]
        return out

    def check(self) -> None:
        """CalibrationError naming the markers in doubt, when there are any."""
        if self.in_doubt:
            raise CalibrationError(
                f"the static pose cannot be labelled unambiguously: in doubt are "
                f"{', '.join(self.in_doubt)}" + (f"; not found: {', '.join(self.missing)}" if self.missing else "")
            )


class StaticLabeller:
    """The static labelling stage: ``process(points_mm (N, 3)) -> StaticLabels`` (module docstring)."""

    def __init__(self, markerset: MarkerSet, settings: LabellingConfig = LabellingConfig()):
        self.markerset = markerset
        self.settings = settings
        self.template, self.sigma = atlas.template(markerset)  # (M, 3) NaN: unplaced; (M,) mm
        owner = atlas.owners(markerset)
        names = markerset.names
        self._segments = list(markerset.segments)
        self._members = [np.array([names.index(m) for m in markerset.segment_markers(s)]) for s in self._segments]
        self._owner = np.array([self._segments.index(owner[n]) if n in owner else -1 for n in names])
        placer = atlas.placers(markerset)
        self._placer = np.array([self._segments.index(placer[n]) if n in placer else -1 for n in names])
        """The segment whose fit places each marker (:func:`.atlas.placers`)."""
        self._placed = np.isfinite(self.template).all(axis=1)
        self._clusters = [
            (s, np.array([names.index(m) for m in d.tracking]))
            for s, d in enumerate(markerset.segments.values())
            if all(markerset.markers[m].position_mm is not None for m in d.tracking)
        ]
        """(segment, its tracking markers) of the rigid clusters: segments whose tracking markers all have
        position_mm."""
        unplaced = [n for n, ok in zip(names, self._placed) if not ok]
        if unplaced:
            log.info(
                "static labelling: no template place for %s (labelled by elimination in their segment)",
                ", ".join(unplaced),
            )

    def process(self, points_mm: np.ndarray) -> StaticLabels:
        """Label the points (N, 3) mm (NaN rows are ignored); the labels index ``points_mm``."""
        points = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        rows = np.flatnonzero(np.isfinite(points).all(axis=1))
        labels = self._process(points[rows])
        return dataclasses.replace(labels, point=np.where(labels.point >= 0, rows[labels.point], -1))

    def _process(self, points: np.ndarray) -> StaticLabels:
        if len(points) < 3:
            raise CalibrationError(f"static labelling: {len(points)} points, too few to label")
        expected, heading, point, coarse = self._body(points)
        body = expected
        radius, sigma = np.full(len(expected), coarse), self.sigma
        for _ in range(ROUNDS):
            expected, sigma, ambiguous = self._segments_fitted(expected, points, point, radius, body)
            point = _assign(expected, points, sigma, self.settings.gate_sigmas)
            radius = self.settings.gate_sigmas * sigma
        free = np.ones(len(points), bool)
        free[point[point >= 0]] = False
        rest = _assign(np.where((point < 0)[:, None], expected, np.nan), points, 1.0, coarse, free)
        point = np.where(rest >= 0, rest, point)  # markers still unmatched: the points left, coarsely
        return self._labels(points, expected, sigma, point, heading, ambiguous)

    # --- stage 1: the whole body ------------------------------------------------------------------------------

    def _body(self, points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float]:
        """The template fitted to the points as a whole (M, 3) mm (unplaced markers at their segment's centre),
        the heading (degrees), the assignment (M,) and its gate (mm)."""
        t = self.template
        top = np.sort(points[:, 2])[-3:].mean() / np.sort(t[self._placed, 2])[-3:].mean()
        best = None
        for k in range(HEADINGS):
            heading = 2 * np.pi * k / HEADINGS
            placed = _similar(t, top, heading, np.zeros(3))
            placed += points.mean(axis=0) - np.nanmean(placed, axis=0)
            gate = self.settings.gate_mm * top
            for _ in range(ROUNDS):
                point = _assign(placed, points, 1.0, gate)
                ok = point >= 0
                if ok.sum() < 3:
                    break
                scale, heading, shift = _fit_similar(t[ok], points[point[ok]])
                placed = _similar(t, scale, heading, shift)
            point = _assign(placed, points, 1.0, gate)
            cost = _cost(placed, points, point, gate)
            if best is None or cost < best[0]:
                best = cost, placed, heading, point
        _, placed, heading, point = best
        return self._unplaced_at_centres(placed), float(np.degrees(heading)), point, gate

    def _unplaced_at_centres(self, expected: np.ndarray) -> np.ndarray:
        """Markers without a template place, put at the centre of their segment's placed markers."""
        out = expected.copy()
        for i in np.flatnonzero(~self._placed):
            placed = (
                self._members[self._owner[i]][self._placed[self._members[self._owner[i]]]]
                if self._owner[i] >= 0
                else []
            )
            if len(placed):  # (a segment of unplaced markers only: nowhere)
                out[i] = expected[placed].mean(axis=0)
        return out

    # --- stage 2: segment by segment --------------------------------------------------------------------------

    def _segments_fitted(
        self, expected: np.ndarray, points: np.ndarray, point: np.ndarray, radius_mm: np.ndarray, body: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every segment's template markers moved by the rigid fit of its matched ones (rigid clusters: found
        whole among the points within ``radius_mm`` (M,) of their places, the way that fits ``body`` (M, 3) mm,
        the whole-body fit, clearly best; see the module docstring). Returns the places (M, 3) mm, their σ (M,)
        mm and which markers are ambiguous (M,) bool: cluster markers whose points another way of fitting the
        cluster exchanges, and that the body cannot tell apart."""
        measured = np.full(expected.shape, np.nan)
        measured[point >= 0] = points[point[point >= 0]]
        rows = [m[self._placed[m]] for m in self._members]
        table = np.concatenate(rows)
        fitter = GroupFit(
            [np.arange(len(r)) + o for r, o in zip(rows, np.cumsum([0] + [len(r) for r in rows]))], expected[table]
        )
        fit_rows = measured[table]
        sigma = self.sigma.copy()
        ambiguous = np.zeros(len(expected), bool)
        for s, members in self._clusters:  # found whole, near their place
            near = np.flatnonzero(
                (np.linalg.norm(points[:, None] - expected[members][None], axis=2) <= radius_mm[members]).any(axis=1)
            )
            found, doubt = self._cluster(members, points[near], body)
            ambiguous[members] = doubt
            if (found >= 0).sum() >= 3:
                measured[members] = np.where((found >= 0)[:, None], points[near[np.maximum(found, 0)]], np.nan)
                fit_rows = np.where((fitter.group == s)[:, None], np.nan, fit_rows)  # the cluster alone fixes it
                cluster = (fitter.group == s) & np.isin(table, members)
                fit_rows[cluster] = measured[table[cluster]]
                sigma[members] = self.settings.cluster_mm
        pose, _ = fitter.fit(fit_rows)
        placed = fitter.place(pose)  # (R, 3)
        mine = (self._placer[table] == fitter.group) & pose.valid[fitter.group]  # each by its placing segment
        out = expected.copy()
        out[table[mine]] = placed[mine]
        moved = np.zeros(len(out), bool)
        moved[table[mine]] = True
        for s in np.flatnonzero(~pose.valid):
            members = rows[s]
            shared = members[moved[members]]
            if len(shared):
                out[members[self._placer[members] == s]] += (out[shared] - expected[shared]).mean(axis=0)
        return self._unplaced_at_centres(out), sigma, ambiguous

    def _cluster(self, members: np.ndarray, points: np.ndarray, body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A rigid cluster (its ``members``, marker indices) among ``points`` (U, 3) mm: each marker's point (−1: not
        found), and (k,) bool the markers in doubt.

        Every way the cluster's shape fits the points within ``cluster_mm`` (:func:`.geometry.rigid_matches`: a
        symmetric plate fits several ways) is scored against the whole-body fit ``body`` (M, 3) mm, in units of the
        template's σ: the cluster's shape cannot tell its markers apart then, only where they sit on the body can.
        The best way is taken; the markers another way puts elsewhere are in doubt unless the best beats it by
        ``doubt_sigmas``² or more."""
        matches = rigid_matches(self.template[members], points, self.settings.cluster_mm)
        doubt = np.zeros(len(members), bool)
        if not matches:
            return np.full(len(members), -1), doubt
        if len(matches) == 1:
            return matches[0][0], doubt
        sigma = self.sigma[members]

        def score(found: np.ndarray) -> float:
            ok = found >= 0
            d2 = ((body[members[ok]] - points[found[ok]]) ** 2).sum(axis=1) / sigma[ok] ** 2
            return float(np.nansum(d2) + self.settings.gate_sigmas**2 * (~ok).sum())

        costs = np.array([score(found) for found, _ in matches])
        order = np.argsort(costs, kind="stable")
        best = matches[order[0]][0]
        for other in order[1:]:
            if costs[other] - costs[order[0]] < self.settings.doubt_sigmas**2:
                doubt |= matches[other][0] != best
        if doubt.any():
            log.debug(
                "static labelling: the cluster %s fits its points %d ways; in doubt: %s",
                ", ".join(self.markerset.names[m] for m in members),
                len(matches),
                ", ".join(self.markerset.names[m] for m in members[doubt]),
            )
        return best, doubt

    # --- assignment and doubt ---------------------------------------------------------------------------------

    def _labels(
        self,
        points: np.ndarray,
        expected: np.ndarray,
        sigma: np.ndarray,
        point: np.ndarray,
        heading: float,
        ambiguous: np.ndarray,
    ) -> StaticLabels:
        names = self.markerset.names
        d2 = ((expected[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)  # (M, N) mm², NaN: unplaced
        cost = d2 / sigma[:, None] ** 2  # in σ²
        found = np.flatnonzero(point >= 0)
        own = cost[found, point[found]]
        swap = cost[found][:, point[found]]  # marker i on marker j's point
        gain = swap + swap.T - own[:, None] - own[None, :]  # exchanging i and j
        np.fill_diagonal(gain, np.inf)
        free = np.setdiff1d(np.arange(len(points)), point[found])
        other = cost[found][:, free] - own[:, None] if len(free) else np.full((len(found), 1), np.inf)
        missing = np.flatnonzero((point < 0) & self._placed)
        instead = cost[missing][:, point[found]] - own[None, :]  # a missing marker on i's point
        limit = self.settings.doubt_sigmas**2
        doubt = np.zeros(len(names), bool)
        doubt[found] = (gain < limit).any(axis=1) | (other < limit).any(axis=1) | (instead < limit).any(axis=0)
        doubt[missing] = (instead < limit).any(axis=1)
        for s, members in enumerate(self._members):  # two unplaced markers of a segment
            lost = members[~self._placed[members] & (self._owner[members] == s)]
            if len(lost) > 1:
                doubt[lost] = True
        doubt |= ambiguous
        point = np.where(ambiguous, -1, point)  # a cluster that fits either way: left unlabelled
        found = np.flatnonzero(point >= 0)
        error = np.full(len(names), np.nan)
        error[found] = np.sqrt(d2[found, point[found]])
        labels = StaticLabels(
            names,
            point,
            expected,
            error,
            tuple(n for n, d in zip(names, doubt) if d),
            tuple(n for n, p, a in zip(names, point, ambiguous) if p < 0 and not a),
            heading,
        )
        log.debug(
            "static labelling: %d of %d markers found (heading %.0f°), median error %.1f mm%s",
            len(found),
            len(names),
            heading,
            np.median(error[found]) if len(found) else np.nan,
            f"; in doubt: {', '.join(labels.in_doubt)}" if labels.in_doubt else "",
        )
        return labels


def _assign(
    expected: np.ndarray, points: np.ndarray, scale: np.ndarray | float, gate: float, usable: np.ndarray | None = None
) -> np.ndarray:
    """(M,) the point each marker takes (−1: none) by the optimal assignment of squared distances in units of
    ``scale`` ((M,) or one, mm), within ``gate`` (same units), among the ``usable`` (N,) points (default all)."""
    d2 = ((expected[:, None, :] - points[None, :, :]) ** 2).sum(axis=2) / np.reshape(scale, (-1, 1)) ** 2
    d2 = np.where(np.isfinite(d2) & (d2 <= gate**2), d2, _UNMATCHED)
    if usable is not None:
        d2[:, ~usable] = _UNMATCHED
    rows, cols = linear_sum_assignment(d2)
    point = np.full(len(expected), -1)
    ok = d2[rows, cols] < _UNMATCHED
    point[rows[ok]] = cols[ok]
    return point


def _cost(expected: np.ndarray, points: np.ndarray, point: np.ndarray, gate_mm: float) -> float:
    """Matching cost: squared distances of the matched markers, ``gate_mm``² for each one not matched."""
    ok = point >= 0
    placed = np.isfinite(expected).all(axis=1)
    return float(((expected[ok] - points[point[ok]]) ** 2).sum() + gate_mm**2 * (placed & ~ok).sum())


def _similar(template: np.ndarray, scale: float, heading: float, shift: np.ndarray) -> np.ndarray:
    """The template scaled, turned by ``heading`` (rad) about the vertical and shifted (mm)."""
    c, s = np.cos(heading), np.sin(heading)
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return scale * template @ turn.T + shift


def _fit_similar(template: np.ndarray, points: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Scale, heading (rad) and shift (3,) mm of the similarity (turn about the vertical) that best maps
    ``template`` (K, 3) onto ``points`` (K, 3) in least squares."""
    a, b = template - template.mean(axis=0), points - points.mean(axis=0)
    heading = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a[:, :2] * b[:, :2]).sum())
    c, s = np.cos(heading), np.sin(heading)
    turned = a @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
    scale = float((turned * b).sum() / (turned * turned).sum())
    return (
        scale,
        float(heading),
        points.mean(axis=0) - scale * template.mean(axis=0) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T,
    )
