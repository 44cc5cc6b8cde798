"""Rigid geometry shared by the static labelling and the tracker: many small rigid fits at once, and finding a rigid
marker cluster among unlabelled points."""

from __future__ import annotations

import functools
import itertools

import numpy as np

from mocapd.daemon.core.arrays import distinct_rows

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
    rt, sides = _least_slender(ref.tobytes(), len(ref), reference_triples)
    r, found = _agreeing_triples(sides, pts, tol_mm, distances)
    if not len(r):
        return []
    measured = np.full((len(r), len(ref), 3), np.nan)  # each hypothesis sees its triple
    measured[np.arange(len(r))[:, None], rt[r]] = pts[found]
    pose, _ = rigid.fit(ref, measured)
    placed = pose.to_gcs(ref[None])  # (H, k, 3); NaN: collinear triple
    dist, near = nearest(placed.reshape(-1, 3), pts)
    dist, near = dist.reshape(placed.shape[:2]), near.reshape(placed.shape[:2])
    hit = dist <= tol_mm  # each placed marker's nearest point, within tol_mm
    idx = np.where(hit, near, -1)  # (H, k)
    found = np.sort(np.where(hit, near, -1 - np.arange(len(ref))), axis=1)
    hit &= (np.diff(found, axis=1) != 0).all(axis=1)[:, None]  # two markers on one point: no match
    count = hit.sum(axis=1)
    if count.max() < 3:
        return []
    rms = np.sqrt(np.where(hit, dist**2, 0.0).sum(axis=1) / np.maximum(count, 1))
    best = np.flatnonzero(count >= (count.max() if least is None else least))
    best = best[np.lexsort((rms[best], -count[best]))]
    return [(idx[h].copy(), float(rms[h])) for h in best[first_rows(idx[best])]]  # each way once, where first


def nearest(queries: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each of ``queries`` (Q, 3) mm's nearest among ``points`` (U, 3) mm (U ≥ 1): its distance (Q,) mm (NaN for
    a NaN query) and index (Q,). By all the squared distances at once through one matrix product, then the chosen
    pairs' distances again exactly: for the tens of points of a frame several times quicker than building a k-d tree
    at each call."""
    d2 = (queries**2).sum(axis=1)[:, None] - 2 * queries @ points.T + (points**2).sum(axis=1)[None]
    index = np.argmin(d2, axis=1)  # (a NaN query: any)
    return np.linalg.norm(queries - points[index], axis=1), index


def first_rows(rows: np.ndarray) -> np.ndarray:
    """The indices of the distinct rows of ``rows`` (R, k), each where it first comes, in the order they come (as
    ``np.unique(rows, axis=0, return_index=True)`` sorted, without its structured-array cost)."""
    return np.sort(distinct_rows(rows))


@functools.lru_cache(maxsize=1024)
def _least_slender(reference: bytes, k: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` unordered triples (T, 3) of the ``k`` reference markers (their coordinates (k, 3) mm as the bytes
    of a float array) whose shortest side is longest, and their sides (T, 3) mm |ij|, |jk|, |ki|: the same for every
    frame a cluster is sought in, so kept."""
    ref = np.frombuffer(reference).reshape(k, 3)
    rt = np.array(list(itertools.combinations(range(k), 3)))
    sides = np.linalg.norm(ref[rt[:, [0, 1, 2]]] - ref[rt[:, [1, 2, 0]]], axis=2)
    keep = np.argsort(-sides.min(axis=1), kind="stable")[:n]
    rt, sides = rt[keep], sides[keep]
    rt.flags.writeable = sides.flags.writeable = False  # (shared by every call)
    return rt, sides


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
