"""Batched N-camera triangulation: the linear DLT solution, its maximum-likelihood refinement, and residuals.

Input: ``points2d`` (C, N, 2) px, the ideal (undistorted) image points of N points in C cameras, NaN where a camera
does not see a point, and the cameras' matrices ``P`` (C, 3, 4). Output (:class:`Triangulation`): the points (N, 3) in
the world unit of P (mm in mocapd), the number of cameras that saw each, and two residuals per point, the RMS
reprojection error (px) and the mean distance from the point to the cameras' rays (mm/ray), the two figures Vicon and
OptiTrack report. A point seen by fewer than two cameras is NaN.

The work is per point, a few dozen operations per camera, and is done in C (``_triangulate.c``, one call per
:meth:`Triangulator.process`, without the interpreter lock; the camera constants it needs are one (C, 18) table made
here). Only the SVD fallback below stays in numpy.

Linear solution. Each camera c that sees point n at (u, v) gives two homogeneous equations in X̃ = (X, 1)::

    (u p3 − p1) · X̃ = 0,   (v p3 − p2) · X̃ = 0        (p1, p2, p3 the rows of P_c)

The estimate is the unit vector X̃ minimising |A X̃| for the stacked equations A (2k, 4), the right singular vector of
the smallest singular value: exactly what BMC's and dltx's DLT reconstruction, aniposelib's ``triangulate_simple`` and
``cv2.triangulatePoints`` compute, so their results are reproduced (to 1e-12 relative, ``bench/``). No SVD is
taken per point: B = AᵀA (4, 4) is accumulated camera by camera, and with B = [[M, m], [mᵀ, β]] the minimiser is
X = −(M − λI)⁻¹ m, where λ, the smallest eigenvalue of B, is the root below M's smallest eigenvalue of the secular
equation g(λ) = β − λ + m·X(λ) = 0, with g′(λ) = −(1 + |X(λ)|²). g is concave there, so Newton's method from λ = 0
(where X₀ = −M⁻¹ m is the inhomogeneous least-squares solution) lands right of the root and then converges to it
quadratically from the right. When λ is far below M's eigenvalues, as it is with matrices scaled to depth (below),
two steps reach float64 rounding (with 0.5 px of noise one step leaves 6e-10 relative error, two 5e-16, against an
80-bit reference); the second is applied to first order, dX/dλ = (M − λI)⁻¹ X. The result is checked per point:
M − λI must have stayed positive definite (else the first step jumped past M's smallest eigenvalue) and the last
step must be below 1e-7 relative. Points that fail, with large residuals (several px) or badly scaled matrices (a
DLT's in mm, whose 3×3 part is of order 0.1), get the SVD of their stacked equations instead, batched in numpy
(np.linalg.svd of (k, 2C, 4)), and their residuals from a second C call. The 3×3 systems are solved by cofactors.

The algebraic error weights each camera by the scale of its P. ``Calibration.P`` (and :attr:`Camera.P`) are scaled so
that the homogeneous coordinate is the depth in mm, which makes the weighting independent of where the world origin
is; DLT coefficients (P[2, 3] = 1) weight a camera by the inverse depth of the origin, as BMC's code does.

Refinement: Gauss–Newton on the reprojection error Σ_c |π(P_c X) − (u, v)_c|², the maximum-likelihood estimate under
Gaussian pixel noise, from the inhomogeneous X₀ (the optimum does not depend on the start). A step that increases a
point's cost is undone and damped (Levenberg–Marquardt, per point: the normal matrix's diagonal times 1 + d, d × 0.1
after a good step, max(10 d, 1e-3) after a bad one). The points step together; they stop when no coordinate of any
point's step exceeds ``tol`` (world units), after at most ``max_iterations`` steps.

Residuals, at the final points: the RMS reprojection error, and the distance to each ray, z |e × d| / |d| in the
camera's normalised coordinates (d = K⁻¹ (u, v, 1) the ray, e = K⁻¹ (du, dv, 0) the reprojection residual, z the
point's depth; K with its skew).

Outlier rays (:meth:`Triangulator.drop_outliers`, given a limit in px): point by point, while the largest
reprojection error of a point's rays exceeds the limit, at most C − 2 times, that ray is dropped and the point
solved again from the others (start, refinement and residuals as above; its refinement then stops on its own
steps). Only points whose RMS × √n exceeds the limit can have such a ray, and only they are looked at. This too is
one C call (a second one, rarely, for points whose homogeneous solution from fewer rays needs the SVD). As rounds
of numpy calls over the points, for the ~2 points with an outlier ray of a detected 8-camera frame set, it cost
the correspondence stage ~70 µs a set warm.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable

import numpy as np

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import decompose

from . import _triangulate

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, eq=False)
class Triangulation:
    """Triangulated points. ``points_mm`` (N, 3), NaN where fewer than two cameras saw a point (or they could not
    triangulate it); ``n_cameras`` (N,) the cameras that saw it; ``rms_px`` (N,) the RMS over those cameras of the
    reprojection error; ``ray_mm`` (N,) the mean over them of the point's distance to the camera's ray (mm/ray)."""

    points_mm: np.ndarray
    n_cameras: np.ndarray
    rms_px: np.ndarray
    ray_mm: np.ndarray


class Triangulator:
    """Triangulates frame sets for a fixed set of cameras (see the module docstring).

    ``P`` (C, 3, 4): the cameras' matrices. ``undistort``: maps observed ``points2d`` (C, N, 2) px to ideal ones
    before triangulating (``Calibration.undistort``), or None when the points are already ideal. ``refine``: run the
    maximum-likelihood refinement. It stops when no point moves by more than ``tol`` (world units of P: 1e-3 mm), or
    after ``max_iterations`` steps (0: the inhomogeneous linear solution, with its residuals)."""

    def __init__(
        self,
        P: np.ndarray,
        *,
        undistort: Callable[[np.ndarray], np.ndarray] | None = None,
        refine: bool = True,
        max_iterations: int = 10,
        tol: float = 1e-3,
    ) -> None:
        P = np.asarray(P, dtype=float)
        if P.ndim != 3 or P.shape[1:] != (3, 4) or len(P) < 2:
            raise CalibrationError(f"triangulation needs the matrices (C, 3, 4) of two or more cameras, got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise CalibrationError("triangulation: the camera matrices have NaN or infinite entries")
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
            raise ValueError(f"triangulation: max_iterations must be a whole number >= 0, not {max_iterations!r}")
        if not tol >= 0:
            raise ValueError(f"triangulation: tol must be a number >= 0, not {tol!r}")
        self.n_cameras = len(P)
        self.undistort = undistort
        self.refine = refine
        self.max_iterations = int(max_iterations)
        self.tol = float(tol)
        self._steps = self.max_iterations if refine else 0
        """The refinement's steps the C solve takes (none without the refinement)."""
        self._P = P
        K = np.stack([decompose(p)[0] for p in P])  # the intrinsics, for the ray distance
        # One row per camera for the C code: P row after row, 1/fx, 1/fy, skew, cx, cy, and 1/|p3'| (1/λ for
        # P = λ K [R | t], which turns the homogeneous coordinate into the depth).
        self._cameras = np.column_stack(
            [
                P.reshape(-1, 12),
                1 / K[:, 0, 0],
                1 / K[:, 1, 1],
                K[:, 0, 1],
                K[:, 0, 2],
                K[:, 1, 2],
                1 / np.linalg.norm(P[:, 2, :3], axis=1),
            ]
        )

    @classmethod
    def from_calibration(cls, calibration: Calibration, **options) -> Triangulator:
        """The triangulator of a calibration's cameras, which undistorts when any camera has a lens model."""
        distorted = any(c.distorted for c in calibration.cameras)
        return cls(calibration.P, undistort=calibration.undistort if distorted else None, **options)

    def process(self, points2d: np.ndarray) -> Triangulation:
        """``points2d`` (C, N, 2) px, NaN where unseen (observed when the triangulator undistorts) → Triangulation."""
        out, n_cameras = self._solve(self._ideal(points2d))
        return Triangulation(out[:3].T, n_cameras, out[3], out[4])

    def drop_outliers(
        self, points2d: np.ndarray, triangulation: Triangulation, limit_px: float
    ) -> tuple[Triangulation, np.ndarray]:
        """Drop outlier rays from ``triangulation``, :meth:`process`'s of ``points2d`` (C, N, 2) px: point by point,
        while the largest reprojection error of its rays exceeds ``limit_px``, at most C − 2 times, that ray is
        dropped and the point triangulated again from the others (NaN when fewer than two are left). Returns the
        Triangulation of the N points from the rays kept, and the rays dropped (N, C) bool. One C call; points whose
        homogeneous solution from fewer rays is not trusted are solved by the SVD and then looked at again."""
        points2d = self._ideal(points2d)
        if len(triangulation.points_mm) != points2d.shape[1]:
            raise ValueError(
                f"drop_outliers: a triangulation of {len(triangulation.points_mm)} points for "
                f"{points2d.shape[1]} points"
            )
        out = np.vstack([triangulation.points_mm.T, triangulation.rms_px, triangulation.ray_mm])
        counts = np.array(triangulation.n_cameras, dtype=np.int64)
        dropped = np.zeros((points2d.shape[1], self.n_cameras), bool)
        steps = (not self.refine, self._steps, self.tol, limit_px)
        pending = _triangulate.drop(points2d, self._cameras, out, counts, dropped, *steps)
        while pending:
            redo = np.array(pending, dtype=np.int64)
            out[:3, redo] = self._fallback(np.where(dropped[redo].T[..., None], np.nan, points2d[:, redo]))
            pending = _triangulate.drop(points2d, self._cameras, out, counts, dropped, *steps, redo)
        return Triangulation(out[:3].T, counts, out[3], out[4]), dropped

    def _ideal(self, points2d: np.ndarray) -> np.ndarray:
        """``points2d`` (C, N, 2) px checked, as float64, and undistorted when the triangulator undistorts."""
        points2d = np.asarray(points2d)
        if points2d.dtype.kind not in "iuf":
            raise CalibrationError(f"points2d: expected real numbers (px), got an array of {points2d.dtype}")
        if points2d.ndim != 3 or points2d.shape[0] != self.n_cameras or points2d.shape[2] != 2:
            raise CalibrationError(
                f"points2d: expected ({self.n_cameras}, N, 2) for {self.n_cameras} cameras, got {points2d.shape}"
            )
        points2d = points2d.astype(float, copy=False)
        return points2d if self.undistort is None else self.undistort(points2d)

    def _solve(self, points2d: np.ndarray, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The C solve of ideal ``points2d`` (C, N, 2) px, from the linear solution or from ``start`` (N, 3):
        X, Y, Z, rms_px and ray_mm (5, N), and the cameras that saw each point (N,). Where the homogeneous solution
        is not trusted, the SVD's is taken instead, and its residuals computed by a second C call."""
        n = points2d.shape[1]
        out, n_cameras = np.empty((5, n)), np.empty(n, np.int64)
        homogeneous = not self.refine and start is None
        if _triangulate.solve(points2d, self._cameras, out, n_cameras, homogeneous, self._steps, self.tol, start):
            redo = np.flatnonzero(np.isnan(out[0]) & (n_cameras >= 2))
            part = points2d[:, redo]
            out[:, redo] = self._solve(part, self._fallback(part).T)[0]
        return out, n_cameras

    def _fallback(self, points2d: np.ndarray) -> np.ndarray:
        """The homogeneous DLT solution (3, N) of ideal ``points2d`` (C, N, 2) px, NaN where unseen, by a batched SVD
        of the stacked equations (N, 2C, 4), the rows of unseen views zeroed: the fallback of the Newton solution.
        (B's own eigenvectors would be less accurate: forming AᵀA squares the condition number.)"""
        seen = np.isfinite(points2d).all(axis=2)
        u, v = np.where(seen, points2d[..., 0], 0.0), np.where(seen, points2d[..., 1], 0.0)
        P = self._P[:, None]
        rows = np.concatenate([u[..., None] * P[..., 2, :] - P[..., 0, :], v[..., None] * P[..., 2, :] - P[..., 1, :]])
        mask = np.concatenate([seen, seen]).astype(float)
        x = np.linalg.svd((rows * mask[..., None]).transpose(1, 0, 2))[2][:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            return (x[:, :3] / x[:, 3:]).T


def triangulate(points2d: np.ndarray, P: np.ndarray, *, refine: bool = True) -> Triangulation:
    """Triangulate ``points2d`` (C, N, 2) px (ideal, NaN where unseen) with the camera matrices ``P`` (C, 3, 4)."""
    return Triangulator(P, refine=refine).process(points2d)
