"""Multi-camera correspondence: unlabelled centroids in C cameras → 3-D points, each with its rays.

Input: one frame set, the undistorted centroids of every camera (``Centroids.uv_px``, (n_c, 2) px, in the
calibration's camera order), and optionally the tracker's predictions for this frame ((L, 3) mm, NaN where a marker
has none) with their uncertainty (L,) mm. Output (:class:`Markers3D`): the points (N, 3) mm, the centroid each
camera contributed ((N, C), −1 where none), the camera count, the residuals (RMS px and mm/ray) of
:mod:`.triangulate`, and which prediction found each point. Everything is vectorised over points and cameras; pass
1, the usual case while tracking, is one call in C (:mod:`._claim`).

1. **Predicted** (cheap, and the usual case while tracking). Each prediction is projected into every camera and
   claims the free centroid nearest to its projection, within its uncertainty projected at its depth, when it is
   also the prediction projecting nearest to that centroid. Two rays make a predicted point: a prediction resolves
   what two cameras alone cannot.
2. **Unpredicted**, on the centroids left. For every camera pair, the pairs of centroids that lie within
   ``epipolar_px`` of each other's epipolar line (x_bᵀ F x_a = 0) are candidates; their two rays meet, nearly, at
   a seed point. Every camera pair that sees a marker gives a seed within a fraction of a millimetre of it, so one
   seed per 2 mm voxel is kept. Each seed is projected into the other cameras and collects the free centroids
   within ``reprojection_px``; seeds with the same rays are one hypothesis, triangulated (linear DLT) and cleaned
   of rays that do not fit (below). Hypotheses are accepted in rounds: one wins when it scores best (more rays,
   then a smaller residual) among all the live hypotheses that share any of its centroids; the winners take their
   centroids, the others lose those rays and are scored again, until no hypothesis wins.

   Ghost rejection. A ghost — rays of different markers that happen to meet — loses its rays to the real markers,
   which more cameras see, and is left with too few. A hypothesis left with two rays is accepted only when it is
   unambiguous (no other live hypothesis uses its centroids) and consistent with every camera that should see it:
   each camera in whose image it lies (in front, ``border_px`` inside the edges) gives it a ray or shows a centroid
   there (taken by another point, for two markers in line). The same test is not asked of points with three rays
   or more: the body hides a marker from about a third of the cameras, so a camera's silence is no evidence then,
   while three rays that meet are. A marker hidden from all but two cameras is left to the tracker's prediction.
3. **All points** are triangulated together (maximum likelihood, ``refine_steps`` Gauss–Newton steps from the
   linear solution; 0: the linear DLT). A ray is an outlier when its reprojection error
   exceeds ``reprojection_px``, or ``outlier_factor`` times the median RMS residual of the frame's points (a spot
   of two merged markers, or another marker's that passed within the radius): the worst is dropped and the point
   triangulated again, while any is left. Free centroids within ``reprojection_px`` of a point's projection, in
   cameras it has no ray from, are then added to it. An unpredicted point within ``separation_mm`` of a predicted
   one (the same marker, from rays its prediction missed) is dropped. So is a point of two rays whose centroid in
   each of its cameras lies within a marker's image (``separation_mm`` at its depth) of another point that camera
   has no ray from: the spots may be that marker's merged with it, or its alone, and two rays cannot tell (a
   prediction claimed them: cadop's forefoot, a first metatarsal head hidden from the others, took a point 10 mm off
   it that two cameras' spots merged with the toe marker's made, within the tracker's gates).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np

from mocapd.daemon.core.arrays import distinct_rows
from mocapd.daemon.core.config import CorrespondConfig
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration

from . import _claim
from .triangulate import Triangulator

log = logging.getLogger(__name__)

MIN_NOISE_POINTS = 8
"""The frame's median residual sets the outlier limit when it has at least this many points."""
SEED_VOXEL_MM = 2.0
"""Seeds (candidate pairs' ray midpoints) in the same voxel of this size are one: every camera pair that sees a
marker gives a seed within a fraction of a millimetre of it."""
_VOXEL_KEY = np.array([1, 1 << 21, 1 << 42])
"""Packs voxel indices (within ±2²⁰ voxels: ±2 km) into one int64 key."""
_FAR = 1e9
"""A coordinate (px) for what may not match: its squared distance to anything real is huge."""
MAX_ROUNDS = 8
"""Rounds of hypothesis selection (each accepts every local winner; two or three usually settle a frame)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Markers3D:
    """The unlabelled 3-D markers of one frame set.

    ``points_mm`` (N, 3); ``rays`` (N, C) int, the index of the centroid camera c contributed (in that camera's
    ``uv_px`` order), −1 where it contributed none; ``n_cameras`` (N,); ``rms_px`` (N,) the RMS reprojection error
    over the rays; ``ray_mm`` (N,) the mean distance from the point to its rays; ``predicted`` (N,) int, the row of
    the prediction that found the point, −1 for a point found without one. ``camera_ids`` (C,) names the columns."""

    camera_ids: tuple[str, ...]
    points_mm: np.ndarray
    rays: np.ndarray
    n_cameras: np.ndarray
    rms_px: np.ndarray
    ray_mm: np.ndarray
    predicted: np.ndarray

    def __len__(self) -> int:
        return len(self.points_mm)


def fundamental(Pa: np.ndarray, Pb: np.ndarray) -> np.ndarray:
    """Fundamental matrices F (K, 3, 3) of camera pairs ``Pa``, ``Pb`` (K, 3, 4): x_bᵀ F x_a = 0 for the images x_a,
    x_b (homogeneous px) of one point. F = [e_b]ₓ P_b P_a⁺, with e_b = P_b c_a the epipole of a's centre c_a."""
    centre = np.concatenate([-np.linalg.solve(Pa[:, :, :3], Pa[:, :, 3:]), np.ones((len(Pa), 1, 1))], axis=1)
    e = (Pb @ centre)[:, :, 0]
    cross = np.zeros((len(Pa), 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -e[:, 2], e[:, 1], -e[:, 0]
    cross -= cross.transpose(0, 2, 1)
    return cross @ Pb @ np.linalg.pinv(Pa)


class Reconstructor:
    """The correspondence stage (see the module docstring): ``process(centroids, predicted_mm) -> Markers3D``.

    ``calibration``: the cameras, in the order the centroids come in."""

    def __init__(self, calibration: Calibration, settings: CorrespondConfig = CorrespondConfig()):
        if len(calibration.cameras) < 2:
            raise CalibrationError("correspondence needs two or more cameras")
        self.settings = settings
        self.camera_ids = calibration.ids
        P = calibration.P
        self.n_cameras = len(P)
        self._P = np.ascontiguousarray(P, dtype=float)  # as _claim reads it
        self._linear = Triangulator(P, refine=False)
        self._triangulator = (
            Triangulator(P, max_iterations=settings.refine_steps) if settings.refine_steps else self._linear
        )
        size = np.array([c.resolution for c in calibration.cameras], dtype=float)
        self._lo = settings.border_px - 0.5
        self._hi = size - 0.5 - settings.border_px  # (C, 2) px
        self._focal = np.array([c.K[0, 0] for c in calibration.cameras])  # (C,) px
        self._Pt = P.reshape(-1, 4).T.copy()  # (4, 3C): X̃ → all h
        self._Minv = np.linalg.inv(P[:, :, :3])  # pixel → ray direction
        self._centre = -np.einsum("cij,cj->ci", self._Minv, P[:, :, 3])  # (C, 3) mm
        a, b = np.triu_indices(self.n_cameras, 1)
        self._pair_a, self._pair_b = a, b
        self._F = fundamental(P[a], P[b])

    # --- public ------------------------------------------------------------------------------------------------

    def process(
        self, centroids: Sequence, predicted_mm: np.ndarray | None = None, predicted_gate_mm: np.ndarray | None = None
    ) -> Markers3D:
        """``centroids``: per camera, a :class:`~mocapd.daemon.stages.detect.Centroids` or its ``uv_px`` (n_c, 2) px
        (undistorted); ``predicted_mm`` (L, 3) mm, NaN rows for markers without a prediction, and
        ``predicted_gate_mm`` (L,) their uncertainty (mm; default ``prediction_px`` in every image) → Markers3D."""
        uv = self._pad(centroids)
        free = np.isfinite(uv[..., 0])
        rays, origin = np.zeros((0, self.n_cameras), int), np.zeros(0, int)
        if predicted_mm is not None and len(predicted_mm):
            rays, origin = self._predicted(uv, free, np.asarray(predicted_mm, dtype=float), predicted_gate_mm)
        cold = self._unpredicted(uv, free)
        rays = np.concatenate([rays, cold])
        origin = np.concatenate([origin, np.full(len(cold), -1)])
        tri, rays = self._grow(uv, free, self._solve(uv, rays, self._triangulator))
        keep = (rays >= 0).sum(axis=1) >= 2
        keep &= ~self._duplicate(tri.points_mm, origin, keep)
        keep &= ~self._merged(uv, tri.points_mm, rays, keep)
        return Markers3D(
            self.camera_ids,
            tri.points_mm[keep],
            rays[keep],
            tri.n_cameras[keep],
            tri.rms_px[keep],
            tri.ray_mm[keep],
            origin[keep],
        )

    # --- helpers -----------------------------------------------------------------------------------------------

    def _pad(self, centroids: Sequence) -> np.ndarray:
        """(C, n + 1, 2) px, NaN padded (the last row always NaN: index −1 picks it)."""
        if len(centroids) != self.n_cameras:
            raise CalibrationError(f"correspondence: {len(centroids)} centroid sets for {self.n_cameras} cameras")
        arrays = [np.asarray(getattr(c, "uv_px", c), dtype=float).reshape(-1, 2) for c in centroids]
        out = np.full((self.n_cameras, max(len(a) for a in arrays) + 1, 2), np.nan)
        for c, a in enumerate(arrays):
            out[c, : len(a)] = a
        return out

    def _project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Projections (C, K, 2) px of X (K, 3) mm, whether each lies in front and inside the border (C, K), and its
        depth (C, K) mm."""
        h = (X @ self._Pt[:3] + self._Pt[3]).reshape(len(X), self.n_cameras, 3).transpose(1, 0, 2)
        w = h[..., 2]
        with np.errstate(invalid="ignore", divide="ignore"):
            proj = h[..., :2] / w[..., None]
        u, v = proj[..., 0], proj[..., 1]
        inside = (w > 0) & (u >= self._lo) & (v >= self._lo) & (u <= self._hi[:, :1]) & (v <= self._hi[:, 1:])
        return proj, inside, w

    def _gather(self, uv: np.ndarray, rays: np.ndarray) -> np.ndarray:
        """points2d (C, K, 2) px of ray sets ``rays`` (K, C), NaN where a camera has no ray."""
        return uv[np.arange(self.n_cameras)[:, None], rays.T]

    @staticmethod
    def _distance2(proj: np.ndarray, usable: np.ndarray, uv: np.ndarray, free: np.ndarray) -> np.ndarray:
        """(C, K, n) squared distances px² from projections (C, K, 2) to centroids (C, n, 2), at least
        :data:`_FAR` unless the projection is ``usable`` (C, K) and the centroid ``free`` (C, n)."""
        du = np.where(usable, proj[..., 0], -_FAR)[:, :, None] - np.where(free, uv[..., 0], _FAR)[:, None, :]
        dv = np.where(usable, proj[..., 1], -_FAR)[:, :, None] - np.where(free, uv[..., 1], _FAR)[:, None, :]
        du *= du
        dv *= dv
        du += dv
        return du

    def _nearest(
        self, proj: np.ndarray, usable: np.ndarray, uv: np.ndarray, free: np.ndarray, radius_px: float
    ) -> np.ndarray:
        """(C, K): for each projection (C, K, 2) where ``usable`` (C, K), the nearest ``free`` (C, n) centroid within
        ``radius_px`` (−1: none)."""
        d2 = self._distance2(proj, usable, uv, free)
        best = d2.argmin(axis=2)
        C, K = best.shape
        near = d2[np.arange(C)[:, None], np.arange(K), best] <= radius_px**2
        return np.where(near, best, -1)

    def _solve(self, uv: np.ndarray, rays: np.ndarray, triangulator: Triangulator):
        """Triangulate ray sets (K, C), then drop the worst ray of a point while it is an outlier (at most C − 2
        times): its reprojection error exceeds ``reprojection_px``, or ``outlier_factor`` times the median residual
        (RMS px) of the frame's points, and triangulate the point again from the rest. The dropping is one C call,
        point by point (:meth:`Triangulator.drop_outliers`), which looks only at points whose RMS residual allows
        such a ray (rms·√n above the limit). Returns the Triangulation and the rays kept (a new (K, C) array; a
        point left with fewer than two has NaN coordinates)."""
        points2d = self._gather(uv, rays)
        tri = triangulator.process(points2d)
        limit = self.settings.reprojection_px
        finite = tri.rms_px[np.isfinite(tri.rms_px)]
        if len(finite) >= MIN_NOISE_POINTS:
            limit = min(limit, self.settings.outlier_factor * _median(finite))
        tri, dropped = triangulator.drop_outliers(points2d, tri, limit)
        return tri, np.where(dropped, -1, rays)

    # --- pass 1: predictions ----------------------------------------------------------------------------------

    def _predicted(
        self, uv: np.ndarray, free: np.ndarray, predicted: np.ndarray, gate_mm: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray sets (K, C) of the predictions that claimed two or more centroids, and their rows in
        ``predicted``; takes their centroids out of ``free``. In every camera a prediction claims the free centroid
        nearest to its projection, within its gate (``gate_mm`` (L,) projected at the prediction's depth, or
        ``prediction_px``), when it is also the prediction projecting nearest to that centroid (in C,
        :mod:`._claim`: the numpy form's (C, K, n) distances cost more than the rest of the stage while tracking)."""
        origin = np.flatnonzero(np.isfinite(predicted).all(axis=1))
        if not len(origin):
            return np.zeros((0, self.n_cameras), int), origin
        gate = None if gate_mm is None else np.asarray(gate_mm, dtype=float)[origin]
        claimed = _claim.claim(
            uv, free, predicted[origin], self._P, self._lo, self._hi, self._focal, gate, self.settings.prediction_px
        )
        rays = np.frombuffer(claimed, dtype=np.int64).reshape(len(origin), self.n_cameras)
        found = (rays >= 0).sum(axis=1) >= 2
        rays, origin = rays[found], origin[found]
        self._take(free, rays)
        return rays, origin

    def _grow(self, uv: np.ndarray, free: np.ndarray, solved: tuple):
        """Add to the points of ``solved`` (:meth:`_solve`'s Triangulation and rays) the free centroids they project
        onto (within ``reprojection_px``) in cameras they have no ray from, and triangulate those points again.
        Returns the Triangulation and the rays."""
        tri, rays = solved
        if not free.any() or not len(rays):
            return tri, rays
        proj, inside, _ = self._project(tri.points_mm)
        extra = self._nearest(proj, inside & (rays.T < 0), uv, free, self.settings.reprojection_px)
        grown = (extra >= 0).any(axis=0)
        if not grown.any():
            return tri, rays
        rays = np.where(extra.T >= 0, extra.T, rays)
        again, rays[grown] = self._solve(uv, rays[grown], self._triangulator)
        for field in ("points_mm", "n_cameras", "rms_px", "ray_mm"):
            getattr(tri, field)[grown] = getattr(again, field)
        self._take(free, rays)
        return tri, rays

    @staticmethod
    def _take(free: np.ndarray, rays: np.ndarray) -> None:
        """Mark the centroids of ray sets (K, C) as used in ``free`` (C, n + 1)."""
        point, camera = np.nonzero(rays >= 0)
        free[camera, rays[point, camera]] = False

    # --- pass 2: without predictions ----------------------------------------------------------------------------

    def _candidates(self, uv: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidate centroid pairs of every camera pair: (pair index, centroid in a, centroid in b), each (K,)."""
        x = np.concatenate([np.where(np.isnan(uv), 0.0, uv), np.ones(uv.shape[:2] + (1,))], axis=2)  # (C, n, 3)
        a, b = self._pair_a, self._pair_b
        lines_b = x[a] @ self._F.transpose(0, 2, 1)  # a's points' lines in b
        lines_a = x[b] @ self._F  # b's points' lines in a
        num = np.abs(lines_b @ x[b].transpose(0, 2, 1))  # (P, n_a, n_b)
        norm_b = np.hypot(lines_b[..., 0], lines_b[..., 1])
        norm_a = np.hypot(lines_a[..., 0], lines_a[..., 1])
        limit = self.settings.epipolar_px * np.minimum(norm_b[:, :, None], norm_a[:, None, :])
        ok = (num <= limit) & free[a][:, :, None] & free[b][:, None, :]
        return np.nonzero(ok)

    def _seeds(self, uv: np.ndarray, pair: np.ndarray, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The midpoints (K, 3) mm of the closest approach of the candidates' two rays, and whether both rays
        reach it forwards (K,)."""
        a, b = self._pair_a[pair], self._pair_b[pair]
        x = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=2)
        da = np.einsum("kij,kj->ki", self._Minv[a], x[a, i])
        db = np.einsum("kij,kj->ki", self._Minv[b], x[b, j])
        ca, cb = self._centre[a], self._centre[b]
        w0 = ca - cb
        aa, ab, bb = (da * da).sum(1), (da * db).sum(1), (db * db).sum(1)
        aw, bw = (da * w0).sum(1), (db * w0).sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            den = aa * bb - ab * ab
            s, t = (ab * bw - bb * aw) / den, (aa * bw - ab * aw) / den
        return 0.5 * (ca + s[:, None] * da + cb + t[:, None] * db), (s > 0) & (t > 0)

    def _unpredicted(self, uv: np.ndarray, free: np.ndarray) -> np.ndarray:
        """Ray sets (K, C) of the points found among the ``free`` centroids (see the module docstring); takes
        their centroids out of ``free``."""
        C = self.n_cameras
        if (free.sum(axis=1) > 0).sum() < 2:
            return np.zeros((0, C), int)
        index = np.argsort(~free, axis=1, kind="stable")[:, : free.sum(axis=1).max() + 1]  # free ones first
        sub = np.take_along_axis(uv, index[..., None], axis=1)
        sub_free = np.take_along_axis(free, index, axis=1)
        sub[~sub_free] = np.nan
        hyp = self._hypotheses(sub, sub_free, uv)
        rays = np.where(hyp >= 0, index[np.arange(C), np.maximum(hyp, 0)], -1)
        self._take(free, rays)
        return rays

    def _hypotheses(self, uv: np.ndarray, free: np.ndarray, everything: np.ndarray) -> np.ndarray:
        """The accepted hypotheses (K, C) among the free centroids ``uv`` (C, n, 2) (NaN where not ``free``);
        ``everything``: all the frame's centroids (C, m, 2), for the ghost test."""
        C = self.n_cameras
        pair, i, j = self._candidates(uv, free)
        X, ahead = self._seeds(uv, pair, i, j)
        pair, i, j, X = pair[ahead], i[ahead], j[ahead], X[ahead]
        if not len(X):
            return np.zeros((0, C), int)
        _, first = np.unique(np.floor(X / SEED_VOXEL_MM).astype(np.int64) @ _VOXEL_KEY, return_index=True)
        pair, i, j, X = pair[first], i[first], j[first], X[first]  # one seed per voxel: a marker's pairs agree
        proj, inside, _ = self._project(X)
        support = self._nearest(proj, inside, uv, free, self.settings.reprojection_px).T  # (K, C)
        k = np.arange(len(X))
        support[k, self._pair_a[pair]], support[k, self._pair_b[pair]] = i, j
        tri, hyp = self._solve(uv, support[distinct_rows(support)], self._linear)
        count = (hyp >= 0).sum(axis=1)
        fits = count >= 2
        hyp, count, rms, X = hyp[fits], count[fits], tri.rms_px[fits], tri.points_mm[fits]
        explained = count >= 3
        two = ~explained  # only two-ray ones need the test
        proj, inside, _ = self._project(X[two])
        explained[two] = self._explained(proj, inside, everything, hyp[two])
        if not explained.any():  # neither three rays nor a two-ray one explained: none would be accepted
            return np.zeros((0, C), int)
        quality = -0.5 * rms / self.settings.reprojection_px - 1e-9 * np.arange(len(hyp))
        return hyp[self._select(hyp, quality, explained=explained, slots=free.shape[1])]

    def _explained(self, proj: np.ndarray, inside: np.ndarray, uv: np.ndarray, hyp: np.ndarray) -> np.ndarray:
        """(K,) whether every camera in whose image a hypothesis lies (``proj``, ``inside`` (C, K)) either gives it a
        ray or shows a centroid (any, used or free) within ``reprojection_px`` of it."""
        anything = np.isfinite(uv[..., 0])
        found = self._nearest(proj, inside & (hyp.T < 0), uv, anything, self.settings.reprojection_px)
        return ((found >= 0) | ~inside | (hyp.T >= 0)).all(axis=0)

    def _select(self, hyp: np.ndarray, quality: np.ndarray, *, explained: np.ndarray, slots: int) -> np.ndarray:
        """Indices of the hypotheses (K, C) accepted in rounds of local winners (module docstring). A hypothesis
        scores its number of rays plus ``quality`` (K,) in (−1, 0] (unique: ties are broken by it). One left with
        two rays is accepted only when ``explained`` (K,) and alone (no other live hypothesis uses its centroids)."""
        C = self.n_cameras
        hyp = hyp.copy()
        alive = np.ones(len(hyp), bool)
        accepted = []
        slot = hyp + slots * np.arange(C)  # (K, C) a centroid's id over all cameras
        for _ in range(MAX_ROUNDS):
            ray = hyp >= 0
            count = ray.sum(axis=1)
            alive &= count >= 2
            if not alive.any():
                break
            score = count + quality
            member = ray & alive[:, None]
            best = np.full(C * slots, -np.inf)
            np.maximum.at(best, slot[member], np.broadcast_to(score[:, None], hyp.shape)[member])
            users = np.bincount(slot[member], minlength=C * slots)
            wins = alive & np.where(ray, score[:, None] >= best[np.where(ray, slot, 0)], True).all(axis=1)
            alone = np.where(ray, users[np.where(ray, slot, 0)] == 1, True).all(axis=1)
            take = wins & ((count >= 3) | (alone & explained))
            if not take.any():
                break
            accepted.append(np.flatnonzero(take))
            taken = np.zeros(C * slots, bool)
            taken[slot[take][hyp[take] >= 0]] = True
            alive &= ~take
            lost = ray & taken[np.where(ray, slot, 0)]
            hyp[lost] = -1
            slot[lost] = -1
        return np.concatenate(accepted) if accepted else np.zeros(0, int)

    def _duplicate(self, X: np.ndarray, origin: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """(K,) unpredicted points within ``separation_mm`` of a kept predicted point."""
        cold = keep & (origin < 0)
        warm = keep & (origin >= 0)
        out = np.zeros(len(X), bool)
        if cold.any() and warm.any():
            d2 = ((X[cold][:, None] - X[warm][None]) ** 2).sum(axis=2)
            out[cold] = d2.min(axis=1) < self.settings.separation_mm**2
        return out

    def _merged(self, uv: np.ndarray, X: np.ndarray, rays: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """(K,) the ``keep`` points of two rays whose centroid, in each of their two cameras, may be another kept
        point's spot: one that lies in that camera's image, has no ray from it, and projects within a marker's image
        of the centroid (``separation_mm`` seen at its depth), its spot merged with this one's or taken for it.
        ``uv`` (C, n + 1, 2) px the centroids, X (K, 3) mm the points, ``rays`` (K, C) theirs."""
        two = np.flatnonzero(keep & ((rays >= 0).sum(axis=1) == 2))
        out = np.zeros(len(X), bool)
        if not len(two):
            return out
        proj, inside, depth = self._project(X)
        unseen = inside & keep & (rays.T < 0)  # (C, K): in the image, and no ray from it
        camera = np.nonzero(rays[two] >= 0)[1].reshape(len(two), 2)  # (T, 2)
        centroid = uv[camera, rays[two[:, None], camera]]  # (T, 2, 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            reach = self.settings.separation_mm * self._focal[camera][..., None] / depth[camera]  # (T, 2, K) px
        near = ((proj[camera] - centroid[:, :, None]) ** 2).sum(axis=3) <= reach**2
        out[two] = (near & unseen[camera]).any(axis=2).all(axis=1)
        return out


def _median(values: np.ndarray) -> float:
    """The median of a non-empty 1-D array, as ``np.median`` gives it (the mean of the two middle values of an even
    count), at a fraction of its cost for a frame's few dozen residuals."""
    ordered = np.sort(values)
    middle = len(ordered) // 2
    return float((ordered[middle] + ordered[-middle - 1]) / 2)
