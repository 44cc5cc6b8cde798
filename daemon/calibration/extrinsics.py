"""The rig's first extrinsics from wand samples alone: pairwise essential matrices, chained over the camera graph.

1. **Pairs.** For every two cameras, the wand markers both saw (normalised image coordinates, K⁻¹ of the undistorted
   centroids) give the essential matrix by OpenCV's USAC with local optimisation (``cv2.findEssentialMat``,
   ``USAC_ACCURATE``, threshold :data:`RANSAC_PX` at the cameras' focal length: closer to the truth than plain RANSAC's
   best minimal sample) and the relative pose
   ``x_b = R x_a + t`` (``cv2.recoverPose``, the cheirality test).
   With an ambiguous wand (:mod:`.wand`) both orders of b's ends are offered to RANSAC, and each frame keeps the
   order with the smaller Sampson error. The wand is triangulated in the pair's frame: the known distances between
   its markers over those there, median over the inlier frames, give the pair's scale (t in mm). A pair is usable
   with :data:`MIN_PAIR_POINTS` markers seen by both in its inlier frames.
2. **Graph.** The cameras are nodes and the usable pairs edges, weighted by those counts. The maximum
   spanning tree keeps, for every camera, its best-connected path to the root, the camera with the most inlier
   markers over its pairs. The world frame is the root camera's (in mm), and each camera's pose is chained from
   the root along the tree: ``R_b = R_ab R_a``, ``t_b = R_ab t_a + t_ab``. Nothing depends on a starting guess.
3. **Flips** (ambiguous wands only). In each frame the lowest-numbered camera that saw the wand is the reference;
   every other camera keeps the order of its ends with the smaller Sampson error against it, under the chained poses.

A camera that no usable pair connects to the root is a CalibrationError naming it.
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.cameras import Camera

from .wand import WandSamples

log = logging.getLogger(__name__)

RANSAC_PX = 1.0
"""The RANSAC inlier threshold of the essential matrices, px."""
MIN_PAIR_POINTS = 60
"""A camera pair needs this many markers seen by both (20 frames of a 3-marker wand), in frames consistent with its
essential matrix."""
RANSAC_FRAMES = 600
"""At most this many frames (evenly spread) go into a pair's RANSAC; all of them go into its inlier count."""


@dataclasses.dataclass(frozen=True, eq=False)
class PairPose:
    """The relative pose of cameras ``a`` and ``b``: ``x_b = R x_a + t_mm``; ``inliers`` the markers seen by both
    in the frames that fit."""

    a: int
    b: int
    R: np.ndarray
    t_mm: np.ndarray
    inliers: int


def normalized(samples: WandSamples, cameras: list[Camera]) -> np.ndarray:
    """(F, C, M, 2): the samples in normalised image coordinates (undistorted, K⁻¹), NaN where unseen."""
    uv = samples.uv
    out = np.empty_like(uv)
    for c, camera in enumerate(cameras):
        flat = uv[:, c].reshape(-1, 2)
        out[:, c] = camera.normalize(camera.undistort(flat)).reshape(uv[:, c].shape)
    return out


def _flip(x: np.ndarray) -> np.ndarray:
    """The wand samples (..., M, 2) with the end markers swapped."""
    return x[..., ::-1, :]


def sampson(E: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Sampson errors (...,) (normalised units squared) of correspondences ``xa``, ``xb`` (..., 2) under
    ``x_bᵀ E x_a = 0``; ``E`` (3, 3) or (..., 3, 3)."""
    ha = np.concatenate([xa, np.ones(xa.shape[:-1] + (1,))], axis=-1)
    hb = np.concatenate([xb, np.ones(xb.shape[:-1] + (1,))], axis=-1)
    Ea = np.einsum("...ij,...j->...i", E, ha)
    Eb = np.einsum("...ji,...j->...i", E, hb)
    num = np.einsum("...i,...i->...", hb, Ea) ** 2
    return num / (Ea[..., 0] ** 2 + Ea[..., 1] ** 2 + Eb[..., 0] ** 2 + Eb[..., 1] ** 2)


def essential(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """E = [t]ₓ R (3, 3) of the relative pose x_b = R x_a + t."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def pair_pose(samples: WandSamples, x: np.ndarray, a: int, b: int, focal_px: float) -> PairPose | None:
    """The relative pose of cameras ``a`` and ``b`` from the normalised samples ``x`` (F, C, M, 2), or None when
    they share too few consistent frames. ``focal_px`` scales the RANSAC threshold."""
    common = samples.observed[:, a] & samples.observed[:, b]  # (F, M)
    both = np.flatnonzero(common.any(axis=1))
    if common.sum() < MIN_PAIR_POINTS:
        return None
    xa, xb, common = x[both, a], x[both, b], common[both]  # (N, M, 2), (N, M)
    ambiguous = samples.target.ambiguous
    pick = np.linspace(0, len(both) - 1, min(len(both), RANSAC_FRAMES)).astype(int)
    pa, pb = xa[pick][common[pick]], xb[pick][common[pick]]
    if ambiguous:  # wand samples: every marker of the frame, in both cameras
        pa, pb = np.concatenate([pa, pa]), np.concatenate([pb, _flip(xb[pick]).reshape(-1, 2)])
    threshold = RANSAC_PX / focal_px
    E, _ = cv2.findEssentialMat(pa, pb, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.9999, threshold=threshold)
    if E is None or E.shape != (3, 3):
        return None
    if ambiguous:
        keep = sampson(E, xa, xb).sum(axis=1) <= sampson(E, xa, _flip(xb)).sum(axis=1)
        xb = np.where(keep[:, None, None], xb, _flip(xb))
    fits = np.where(common, sampson(E, xa, xb) <= threshold**2, True).all(axis=1)
    use = common & fits[:, None]
    if use.sum() < MIN_PAIR_POINTS:
        return None
    _, R, t, _ = cv2.recoverPose(E, xa[use], xb[use], np.eye(3))
    X = np.full(xa.shape[:2] + (3,), np.nan)
    h = cv2.triangulatePoints(np.eye(3, 4), np.column_stack([R, t]), xa[use].T, xb[use].T)
    X[use] = (h[:3] / h[3]).T
    first, second, known = samples.target.pairs
    with np.errstate(invalid="ignore"):
        ratio = known / np.linalg.norm(X[:, first] - X[:, second], axis=2)  # (N, P) mm per unit
    scale = np.nanmedian(ratio) if np.isfinite(ratio).any() else np.nan
    if not scale > 0:
        return None
    return PairPose(a, b, R, t.ravel() * scale, int(use.sum()))


def initialise(samples: WandSamples, cameras: list[Camera]) -> tuple[list[Camera], WandSamples, int]:
    """The chained extrinsics of ``cameras`` (their intrinsics kept), the samples with their flips resolved, and the
    index of the root camera (whose frame is the world's). CalibrationError when the graph is not connected."""
    C = len(cameras)
    x = normalized(samples, cameras)
    focal = np.array([c.K[0, 0] for c in cameras])
    pairs = {}
    for a in range(C):
        for b in range(a + 1, C):
            pose = pair_pose(samples, x, a, b, float(np.sqrt(focal[a] * focal[b])))
            if pose is not None:
                pairs[a, b] = pose
    weight = np.zeros((C, C))
    for (a, b), pose in pairs.items():
        weight[a, b] = weight[b, a] = pose.inliers
    root = int(np.argmax(weight.sum(axis=1)))
    tree = scipy.sparse.csgraph.minimum_spanning_tree(
        scipy.sparse.csr_matrix(np.where(weight > 0, 1.0 / np.maximum(weight, 1), 0.0))
    )
    order, parent = scipy.sparse.csgraph.breadth_first_order(tree, root, directed=False)
    lost = sorted(set(range(C)) - set(order.tolist()))
    if lost:
        names = ", ".join(cameras[c].id for c in lost)
        raise CalibrationError(
            f"cameras {names}: no camera shares {MIN_PAIR_POINTS} or more consistent wand marker "
            "observations with them (or with the cameras they do share them with): wave the wand "
            "where they see it together with other cameras"
        )
    R, t = [None] * C, [None] * C
    R[root], t[root] = np.eye(3), np.zeros(3)
    for b in order[1:]:
        a = parent[b]
        pose = pairs[min(a, b), max(a, b)]
        Rab, tab = (pose.R, pose.t_mm) if a < b else (pose.R.T, -pose.R.T @ pose.t_mm)
        R[b], t[b] = Rab @ R[a], Rab @ t[a] + tab
        log.debug("camera %s from %s: %d inlier markers", cameras[b].id, cameras[a].id, pose.inliers)
    chained = [dataclasses.replace(c, R=R[i], t_mm=t[i]) for i, c in enumerate(cameras)]
    if samples.target.ambiguous:
        samples = resolve_flips(samples, x, chained)
    return chained, samples, root


def resolve_flips(samples: WandSamples, x: np.ndarray, cameras: list[Camera]) -> WandSamples:
    """The samples with each camera's end order made consistent, frame by frame, with the frame's reference camera
    (the first that saw it) under the poses of ``cameras`` (see the module docstring)."""
    seen = samples.seen
    reference = np.argmax(seen, axis=1)  # (F,)
    uv = samples.uv.copy()
    for r in range(len(cameras)):
        for c in range(r + 1, len(cameras)):
            frames = np.flatnonzero((reference == r) & seen[:, c])
            if not len(frames):
                continue
            Rrc = cameras[c].R @ cameras[r].R.T
            E = essential(Rrc, cameras[c].t_mm - Rrc @ cameras[r].t_mm)
            xr, xc = x[frames, r], x[frames, c]
            swap = sampson(E, xr, _flip(xc)).sum(axis=1) < sampson(E, xr, xc).sum(axis=1)
            uv[frames[swap], c] = _flip(uv[frames[swap], c])
    return dataclasses.replace(samples, uv=uv)
