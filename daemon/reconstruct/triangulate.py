"""Batched N-camera triangulation: the linear DLT solution, its maximum-likelihood refinement, and residuals.

Input: ``points2d`` (C, N, 2) px, the ideal (undistorted) image points of N points in C cameras, NaN where a camera
does not see a point, and the cameras' matrices ``P`` (C, 3, 4). Output (:class:`Triangulation`): the points (N, 3) in
the world unit of P (mm in mocapd), the number of cameras that saw each, and two residuals per point, the RMS
reprojection error (px) and the mean distance from the point to the cameras' rays (mm/ray), the two figures Vicon and
OptiTrack report. A point seen by fewer than two cameras is NaN.

Linear solution. Each camera c that sees point n at (u, v) gives two homogeneous equations in X̃ = (X, 1)::

    (u p3 − p1) · X̃ = 0,   (v p3 − p2) · X̃ = 0        (p1, p2, p3 the rows of P_c)

The estimate is the unit vector X̃ minimising |A X̃| for the stacked equations A (2k, 4), the right singular vector of
the smallest singular value: exactly what BMC's and dltx's DLT reconstruction, aniposelib's ``triangulate_simple`` and
``cv2.triangulatePoints`` compute, so their results are reproduced (to 1e-12 relative, ``bench/``). No SVD is
taken per point. B = AᵀA (4, 4) is a sum over cameras of terms linear in the monomials (1, u, v, u² + v²)::

    B = Σ_c  S0_c + u S1_c + v S2_c + (u² + v²) S3_c
    S0 = p1p1ᵀ + p2p2ᵀ,  S1 = −(p1p3ᵀ + p3p1ᵀ),  S2 = −(p2p3ᵀ + p3p2ᵀ),  S3 = p3p3ᵀ

so the 10 distinct entries of every point's B are one matrix product (10, 4C) @ (4C, N). With B = [[M, m], [mᵀ, β]],
the minimiser is X = −(M − λI)⁻¹ m, where λ, the smallest eigenvalue of B, is the root below M's smallest eigenvalue
of the secular equation g(λ) = β − λ + m·X(λ) = 0, with g′(λ) = −(1 + |X(λ)|²). g is concave there, so Newton's
method from λ = 0 (where X₀ = −M⁻¹ m is the inhomogeneous least-squares solution) lands right of the root and then
converges to it quadratically from the right. When λ is far below M's eigenvalues, as it is with matrices scaled to
depth (below), two steps reach float64 rounding (with 0.5 px of noise one step leaves 6e-10 relative error, two
5e-16, against an 80-bit reference); the second is applied to first order, dX/dλ = (M − λI)⁻¹ X. The result is
checked per point: M − λI must have stayed positive definite (else the first step jumped past M's smallest
eigenvalue) and the last step must be below 1e-7 relative. Points that fail, with large residuals (several px) or
badly scaled matrices (a DLT's in mm, whose 3×3 part is of order 0.1), get the SVD of their stacked equations
instead, batched (np.linalg.svd of (k, 2C, 4)). The 3×3 systems are solved in closed form (cofactors), batched.

The algebraic error weights each camera by the scale of its P. ``Calibration.P`` (and :attr:`Camera.P`) are scaled so
that the homogeneous coordinate is the depth in mm, which makes the weighting independent of where the world origin
is; DLT coefficients (P[2, 3] = 1) weight a camera by the inverse depth of the origin, as BMC's code does.

Refinement: Gauss–Newton on the reprojection error Σ_c |π(P_c X) − (u, v)_c|², the maximum-likelihood estimate under
Gaussian pixel noise, from the linear solution, batched. The normal equations are built with the same monomial
trick, at the projected points and with weights 1/w² (w the homogeneous coordinate). A step that increases a point's
cost is undone and damped (Levenberg–Marquardt, per point). It stops when every step is below ``tol`` (world units),
after at most ``max_iterations`` steps.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from ..calibration.cameras import decompose
from ..errors import CalibrationError

if TYPE_CHECKING:
    from ..calibration.calfile import Calibration

log = logging.getLogger(__name__)

_SYM3 = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
"""How a symmetric 3×3 matrix is stored here, as 6 rows: the diagonal first (so that it is a slice), then 01 02 12."""
_COF = np.array([1, 0, 0, 4, 3, 3, 2, 2, 1, 5, 5, 4, 5, 4, 3, 3, 4, 0, 5, 4, 3, 2, 1, 5])
"""The cofactors (same order) of a stored matrix a are a[i]·a[j] − a[k]·a[l], with i, j, k, l these four sixes."""
_ADJ = np.array([0, 3, 4, 3, 1, 5, 4, 5, 2])
"""The adjugate (3, 3) from the six cofactors."""
_NEWTON_TOL = 1e-7
"""The linear solution's Newton iteration is trusted when its last step moves X by at most this, relative; the
error left is then of the order of its square."""


def _adjugate(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The adjugates (3, 3, N) and determinants (N,) of N symmetric 3×3 matrices ``a`` (6, N), stored as
    :data:`_SYM3`, by cofactors: a⁻¹ r = adj r / det. A singular matrix gives inf or NaN (call under np.errstate)."""
    f = a.take(_COF, axis=0).reshape(4, 6, -1)
    cof = f[0] * f[1]
    cof -= f[2] * f[3]
    det = a[0] * cof[0]
    det += a[3] * cof[3]
    det += a[4] * cof[4]
    return cof.take(_ADJ, axis=0).reshape(3, 3, -1), det


def _apply(inverse: tuple[np.ndarray, np.ndarray], r: np.ndarray) -> np.ndarray:
    """a⁻¹ r (3, N) for r (3, N), with ``inverse`` = :func:`_adjugate` (a)."""
    adj, det = inverse
    return np.einsum("ijn,jn->in", adj, r) / det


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
    after ``max_iterations`` steps. Large N are processed in blocks of ``block`` points, which keeps them in cache."""

    def __init__(self, P: np.ndarray, *, undistort: Callable[[np.ndarray], np.ndarray] | None = None,
                 refine: bool = True, max_iterations: int = 10, tol: float = 1e-3, block: int = 2048) -> None:
        P = np.asarray(P, dtype=float)
        if P.ndim != 3 or P.shape[1:] != (3, 4) or len(P) < 2:
            raise CalibrationError(f"triangulation needs the matrices (C, 3, 4) of two or more cameras, got {P.shape}")
        if not np.all(np.isfinite(P)):
            raise CalibrationError("triangulation: the camera matrices have NaN or infinite entries")
        self.n_cameras = len(P)
        self.undistort = undistort
        self.refine = refine
        self.max_iterations = max_iterations
        self.tol = tol
        self.block = block
        self._P = P
        p1, p2, p3 = P[:, 0], P[:, 1], P[:, 2]
        outer = lambda a, b: np.einsum("ci,cj->cij", a, b)  # noqa: E731
        S = np.stack([outer(p1, p1) + outer(p2, p2), -(outer(p1, p3) + outer(p3, p1)),
                      -(outer(p2, p3) + outer(p3, p2)), outer(p3, p3)])  # (4 monomials, C, 4, 4)
        rows, cols = zip(*_SYM3)
        entries = [S[:, :, rows, cols], -S[:, :, :3, 3], S[:, :, 3:, 3]]  # M (6), −m (3), β (1)
        self._G = np.concatenate(entries, axis=2).transpose(2, 0, 1).reshape(10, -1).copy()  # (10, 4C)
        self._Q = np.concatenate([p1[:, :3], p2[:, :3], -p3[:, :3]]).T.copy()  # (3, 3C): the gradient's rows
        self._A = P[:, :, :3].transpose(1, 0, 2).reshape(-1, 3).copy()  # (3C, 3): p1 of all, p2 of all, p3 of all
        self._b = P[:, :, 3].T.reshape(-1, 1).copy()  # (3C, 1)
        K = np.stack([decompose(p)[0] for p in P])  # the intrinsics, for the ray distance
        column = lambda a: np.ascontiguousarray(a)[:, None]  # noqa: E731
        self._ifx, self._ify = column(1 / K[:, 0, 0]), column(1 / K[:, 1, 1])
        self._skew, self._cx, self._cy = column(K[:, 0, 1]), column(K[:, 0, 2]), column(K[:, 1, 2])
        self._skewed = bool(np.any(K[:, 0, 1]))
        self._iscale = column(1 / np.linalg.norm(p3[:, :3], axis=1))  # 1/λ for P = λ K [R | t]

    @classmethod
    def from_calibration(cls, calibration: Calibration, **options) -> Triangulator:
        """The triangulator of a calibration's cameras, which undistorts when any camera has a lens model."""
        distorted = any(c.distorted for c in calibration.cameras)
        return cls(calibration.P, undistort=calibration.undistort if distorted else None, **options)

    def process(self, points2d: np.ndarray) -> Triangulation:
        """``points2d`` (C, N, 2) px, NaN where unseen (observed when the triangulator undistorts) → Triangulation."""
        points2d = np.asarray(points2d, dtype=float)
        if points2d.ndim != 3 or points2d.shape[0] != self.n_cameras or points2d.shape[2] != 2:
            raise CalibrationError(f"points2d: expected ({self.n_cameras}, N, 2) for {self.n_cameras} cameras, "
                                   f"got {points2d.shape}")
        if self.undistort is not None:
            points2d = self.undistort(points2d)
        n = points2d.shape[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            if n <= self.block:
                return Triangulation(*self._block(points2d))
            parts = [self._block(points2d[:, i:i + self.block]) for i in range(0, n, self.block)]
        X, n_cameras, rms, ray = (np.concatenate(a) for a in zip(*parts))
        return Triangulation(X, n_cameras, rms, ray)

    def _block(self, points2d: np.ndarray) -> tuple[np.ndarray, ...]:
        """Triangulation's fields for ``points2d`` (C, N, 2)."""
        u, v = points2d[..., 0], points2d[..., 1]
        seen = np.isfinite(u) & np.isfinite(v)
        u, v = np.where(seen, u, 0.0), np.where(seen, v, 0.0)
        mask = seen.astype(float)
        n_cameras = seen.sum(axis=0)
        X = self._linear(u, v, mask, homogeneous=not self.refine)
        valid = (n_cameras >= 2) & np.isfinite(X).all(axis=0)
        everything = valid.all()
        if not everything:
            u, v, mask, X = u[:, valid], v[:, valid], mask[:, valid], X[:, valid]
        X, state = self._refine(X, u, v, mask) if self.refine else (X, self._evaluate(X, u, v, mask))
        n = n_cameras[valid]
        rms, ray = np.sqrt(state[-1] / n), self._ray_distance(u, v, state) / n
        if not everything:
            X, rms, ray = (_scatter(a, valid) for a in (X, rms, ray))
        return X.T, n_cameras, rms, ray

    def _linear(self, u: np.ndarray, v: np.ndarray, mask: np.ndarray, *, homogeneous: bool) -> np.ndarray:
        """The DLT solution (3, N) of zero-filled observations (see the module docstring): the homogeneous one, or
        the inhomogeneous X₀ when ``homogeneous`` is false (a start for the refinement, whose result does not
        depend on it). Inf or NaN where it is undetermined."""
        B = self._G @ np.concatenate([mask, u, v, u * u + v * v])  # (10, N): M (6), −m (3), β
        M, minus_m = B[:6].copy(), B[6:9]
        X = _apply(_adjugate(M), minus_m)
        if not homogeneous:
            return X
        # Newton on g(λ) = β − λ + m·X(λ): a step from λ = 0, then a second one, applied to first order with
        # dX/dλ = (M − λI)⁻¹ X, which reuses the first step's inverse.
        lam = (B[9] - np.einsum("in,in->n", minus_m, X)) / (1.0 + np.einsum("in,in->n", X, X))
        M[:3] -= lam
        inverse = _adjugate(M)
        X = _apply(inverse, minus_m)
        step = (B[9] - lam - np.einsum("in,in->n", minus_m, X)) / (1.0 + np.einsum("in,in->n", X, X))
        correction = step * _apply(inverse, X)
        X += correction
        # Trust it where λ stayed below M's smallest eigenvalue (M − λI positive definite: its leading minors M00,
        # the 2×2 one, which is the cofactor of entry 22, and det are > 0) and the last step was negligible.
        adj, det = inverse
        trusted = (M[0] > 0) & (adj[2, 2] > 0) & (det > 0)
        trusted &= np.einsum("in,in->n", correction, correction) <= _NEWTON_TOL ** 2 * np.einsum("in,in->n", X, X)
        redo = ~trusted & (mask.sum(axis=0) >= 2)
        if redo.any():
            X[:, redo] = self._svd(u[:, redo], v[:, redo], mask[:, redo])
        return X

    def _svd(self, u: np.ndarray, v: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The homogeneous DLT solution (3, N) by a batched SVD of the stacked equations (N, 2C, 4), the rows of
        unseen views zeroed: the fallback of the Newton solution. (B's own eigenvectors would be less accurate:
        forming AᵀA squares the condition number.)"""
        P = self._P[:, None]
        rows = np.concatenate([u[..., None] * P[..., 2, :] - P[..., 0, :], v[..., None] * P[..., 2, :] - P[..., 1, :]])
        x = np.linalg.svd((rows * np.concatenate([mask, mask])[..., None]).transpose(1, 0, 2))[2][:, -1]
        return (x[:, :3] / x[:, 3:]).T

    def _evaluate(self, X: np.ndarray, u: np.ndarray, v: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, ...]:
        """At the points X (3, N): the projections û, v̂, 1/w and masked residuals du, dv (C, N), and the cost (N,)."""
        h = self._A @ X
        h += self._b
        h = h.reshape(3, self.n_cameras, -1)
        iw = 1.0 / h[2]
        uh, vh = h[0] * iw, h[1] * iw
        du, dv = uh - u, vh - v
        du *= mask
        dv *= mask
        return uh, vh, iw, du, dv, np.einsum("cn,cn->n", du, du) + np.einsum("cn,cn->n", dv, dv)

    def _refine(self, X: np.ndarray, u: np.ndarray, v: np.ndarray, mask: np.ndarray
                ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """Gauss–Newton / Levenberg–Marquardt on the reprojection error from X (3, N): the refined X and its state."""
        state = self._evaluate(X, u, v, mask)
        G, damping = self._G[:6], None
        for _ in range(self.max_iterations):
            uh, vh, iw, du, dv, cost = state
            mw = mask * iw
            mw2 = mw * iw
            H = G @ np.concatenate([mw2, mw2 * uh, mw2 * vh, mw2 * (uh * uh + vh * vh)])
            g = self._Q @ np.concatenate([mw * du, mw * dv, mw * (uh * du + vh * dv)])
            if damping is not None:
                H[:3] *= 1.0 + damping
            step = _apply(_adjugate(H), -g)
            candidate = X + step
            new = self._evaluate(candidate, u, v, mask)
            better = new[-1] <= cost
            if better.all():
                X, state = candidate, new
                if damping is not None:
                    damping = damping * 0.1
            else:
                X = np.where(better, candidate, X)
                state = tuple(np.where(better, a, b) for a, b in zip(new, state))
                damping = np.where(better, 0.0 if damping is None else damping * 0.1,
                                   1e-3 if damping is None else np.maximum(damping * 10.0, 1e-3))
            if np.abs(step).max(initial=0.0) <= self.tol:
                break
        return X, state

    def _ray_distance(self, u: np.ndarray, v: np.ndarray, state: tuple[np.ndarray, ...]) -> np.ndarray:
        """The sum (N,) over the seeing cameras of the distance (world units) from each point to the camera's ray
        through its observation (u, v), from the point's state (:meth:`_evaluate`).

        In the camera's normalised coordinates the ray is d = K⁻¹ (u, v, 1) = (x, y, 1) and the point, at depth z,
        is z (d + e) with e = K⁻¹ (du, dv, 0) = (ex, ey, 0); its distance to the ray is z |e × d| / |d|."""
        _, _, iw, du, dv, _ = state
        ey = dv * self._ify
        y = (v - self._cy) * self._ify
        if self._skewed:
            ex = (du - self._skew * ey) * self._ifx
            x = (u - self._cx - self._skew * y) * self._ifx
        else:
            ex = du * self._ifx
            x = (u - self._cx) * self._ifx
        cross = ex * y
        cross -= ey * x
        cross *= cross
        ex *= ex
        ey *= ey
        cross += ex
        cross += ey  # |e × d|²
        x *= x
        y *= y
        x += y
        x += 1.0  # |d|²
        cross /= x
        np.sqrt(cross, out=cross)
        cross *= self._iscale
        cross /= np.abs(iw)
        return cross.sum(axis=0)


def _scatter(values: np.ndarray, where: np.ndarray) -> np.ndarray:
    """``values`` (..., k) placed at the k True entries of ``where`` (N,) along the last axis, NaN elsewhere."""
    out = np.full(values.shape[:-1] + where.shape, np.nan)
    out[..., where] = values
    return out


def triangulate(points2d: np.ndarray, P: np.ndarray, *, refine: bool = True) -> Triangulation:
    """Triangulate ``points2d`` (C, N, 2) px (ideal, NaN where unseen) with the camera matrices ``P`` (C, 3, 4)."""
    return Triangulator(P, refine=refine).process(points2d)
