"""Rigid geometry shared by the static labelling and the tracker: many small rigid fits at once, and finding a rigid
marker cluster among unlabelled points."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from . import rigid

REFERENCE_TRIPLES = 4
"""Reference triples :func:`match_rigid` tries: with a cluster's four least slender triples a cluster seen in part is
still found, at a fraction of the cost of all of them (35 for seven markers)."""


class GroupFit:
    """Rigid fits of G groups of reference points at once (one group per segment, say), with :func:`rigid.fit`.

    ``groups``: G index arrays into a table of R rows; ``reference`` (R, 3) mm: each row's coordinates in its group's
    own frame. The groups are stacked as the "frames" of one batched fit, every group seeing only its own rows.
    """

    def __init__(self, groups: list[np.ndarray], reference: np.ndarray):
        self.reference = np.asarray(reference, dtype=float)
        self.mask = np.zeros((len(groups), len(self.reference)), bool)  # (G, R)
        self.group = np.full(len(self.reference), -1)  # (R,) each row's group
        for g, rows in enumerate(groups):
            self.mask[g, rows] = True
            self.group[rows] = g

    def fit(self, measured: np.ndarray) -> tuple[rigid.Pose, np.ndarray]:
        """``measured`` (R, 3) mm, NaN where unseen → the groups' poses (G frames) and RMS residuals (G,) mm; NaN
        for a group with fewer than three (non-collinear) seen rows."""
        return rigid.fit(self.reference, np.where(self.mask[:, :, None], measured[None], np.nan))

    def place(self, pose: rigid.Pose) -> np.ndarray:
        """(R, 3) mm: every row placed by its group's pose (NaN where the pose is unknown)."""
        g = self.group
        return np.einsum("ri,rij->rj", self.reference, pose.R[g]) + pose.O[g]


def triples(n: int) -> np.ndarray:
    """(T, 3) all ordered triples of distinct indices below ``n``."""
    return np.array(list(itertools.permutations(range(n), 3)), dtype=int).reshape(-1, 3)


def match_rigid(reference: np.ndarray, points: np.ndarray, tol_mm: float) -> tuple[np.ndarray, float]:
    """Find a rigid cluster among unlabelled points: the first (best) of :func:`rigid_matches`, or no marker found
    (all −1) and an RMS of inf when nothing matches."""
    matches = rigid_matches(reference, points, tol_mm)
    return matches[0] if matches else (np.full(len(reference), -1), float("inf"))


def rigid_matches(
    reference: np.ndarray,
    points: np.ndarray,
    tol_mm: float,
    *,
    reference_triples: int = REFERENCE_TRIPLES,
    distances: np.ndarray | None = None,
    least: int | None = None,
) -> list[tuple[np.ndarray, float]]:
    """Every way a rigid cluster fits among unlabelled points, best first.

    ``reference`` (k, 3) mm: the cluster's markers in its own frame (k ≥ 3); ``points`` (U, 3) mm. Each of the
    ``reference_triples`` triples of reference markers whose shortest side is longest is tried against every
    ordered triple of points whose three distances agree within ``tol_mm``; each such match fixes a rigid motion,
    which places the whole cluster. The matches that place the most markers within ``tol_mm`` of a point (each on
    its own point) are returned, each once: the point index of each reference marker (k,) (−1: not found) and the
    RMS error (mm), by increasing RMS (``distances`` (U, U) mm: the points' distances, when the caller has them;
    ``least``: the matches that place this many markers or more instead, three or more, the most first).
    More than one means the cluster fits its points in more than one way within
    the tolerance (a symmetric plate: a half turn exchanges its markers): its geometry alone cannot tell which
    marker is which."""
    ref = np.asarray(reference, dtype=float)
    pts = np.asarray(points, dtype=float)
    if len(ref) < 3 or len(pts) < 3:
        return []
    side = lambda a, t: np.linalg.norm(a[t[:, [0, 1, 2]]] - a[t[:, [1, 2, 0]]], axis=2)  # noqa: E731 (T, 3)
    rt = np.array(list(itertools.combinations(range(len(ref)), 3)))  # reference triples, unordered
    rt = rt[np.argsort(-side(ref, rt).min(axis=1), kind="stable")[:reference_triples]]  # the least slender
    r, found = _agreeing_triples(side(ref, rt), pts, tol_mm, distances)
    if not len(r):
        return []
    measured = np.full((len(r), len(ref), 3), np.nan)  # each hypothesis sees its triple
    measured[np.arange(len(r))[:, None], rt[r]] = pts[found]
    pose, _ = rigid.fit(ref, measured)
    placed = pose.to_gcs(ref[None])  # (H, k, 3); NaN: collinear triple
    flat = placed.reshape(-1, 3)
    ok = np.isfinite(flat).all(axis=1)
    dist = np.full(len(flat), np.inf)
    nearest = np.zeros(len(flat), int)
    dist[ok], nearest[ok] = cKDTree(pts).query(flat[ok], distance_upper_bound=tol_mm)  # (each placed marker's
    dist, nearest = dist.reshape(placed.shape[:2]), np.minimum(nearest, len(pts) - 1).reshape(placed.shape[:2])
    hit = dist <= tol_mm  # nearest point, within tol_mm)
    idx = np.where(hit, nearest, -1)  # (H, k)
    found = np.sort(np.where(hit, nearest, -1 - np.arange(len(ref))), axis=1)
    hit &= (np.diff(found, axis=1) != 0).all(axis=1)[:, None]  # two markers on one point: no match
    count = hit.sum(axis=1)
    if count.max() < 3:
        return []
    rms = np.sqrt(np.where(hit, dist**2, 0.0).sum(axis=1) / np.maximum(count, 1))
    best = np.flatnonzero(count >= (count.max() if least is None else least))
    best = best[np.lexsort((rms[best], -count[best]))]
    _, first = np.unique(idx[best], axis=0, return_index=True)  # each way once, where it comes first
    return [(idx[h].copy(), float(rms[h])) for h in best[np.sort(first)]]


def _agreeing_triples(
    sides: np.ndarray, pts: np.ndarray, tol_mm: float, distances: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The ordered triples (i, j, k) of ``pts`` (U, 3) whose sides |ij|, |jk|, |ki| agree within ``tol_mm`` with
    those of a reference triple, for each row of ``sides`` (T, 3) mm: (H,) the reference triple of each match and
    (H, 3) its points. By pairs first (the pairs of points as far apart as a triple's first side), then the third
    point of each pair: a cost in the number of pairs that agree, not in every ordered triple of points.
    ``distances`` (U, U) mm: the points' distances, when the caller has them."""
    D = np.linalg.norm(pts[:, None] - pts[None], axis=2) if distances is None else distances.copy()
    np.fill_diagonal(D, np.inf)
    t, i, j = np.nonzero(np.abs(D[None] - sides[:, 0, None, None]) <= tol_mm)  # (P,) pairs per triple
    ok = (np.abs(D[j] - sides[t, 1, None]) <= tol_mm) & (np.abs(D[i] - sides[t, 2, None]) <= tol_mm)  # (P, U)
    p, k = np.nonzero(ok)
    return t[p], np.column_stack([i[p], j[p], k])
