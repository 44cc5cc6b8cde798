"""Rigid transformations between the GCS and a segment's LCS (seed eqs 2.3–2.10), and the rigid fit.

A segment pose is the seed's ``R`` (GCS → LCS; its rows are the LCS unit vectors i', j', k' in GCS) and origin
``O`` in the GCS (DESIGN.md, "Conventions"):

    p_lcs = R (p_gcs − O)        (eq 2.9)
    p_gcs = Rᵀ p_lcs + O         (eq 2.10)

Everything is batched over frames: ``R`` is ``(F, 3, 3)``, ``O`` is ``(F, 3)`` mm, and a frame that cannot be built
holds NaN.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

COLLINEAR_MM = 2.0
"""Markers whose RMS distance from their best-fit line is below this (mm) fix no rotation about that line: a fit to
them is refused."""


@dataclasses.dataclass(frozen=True, eq=False)
class Pose:
    """Poses of one segment over F frames: ``R`` ``(F, 3, 3)`` GCS → LCS, ``O`` ``(F, 3)`` mm; NaN where unknown."""

    R: np.ndarray
    O: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """``(F,)`` bool, frames where the pose is known."""
        return np.isfinite(self.R).all(axis=(1, 2)) & np.isfinite(self.O).all(axis=1)

    def to_lcs(self, points: np.ndarray) -> np.ndarray:
        """GCS → LCS (eq 2.9): ``points`` ``(F, 3)`` or ``(F, N, 3)`` mm → the same shape, in the LCS."""
        p = np.asarray(points, dtype=float)
        if p.ndim == 2:
            return np.einsum("fij,fj->fi", self.R, p - self.O)
        return (p - self.O[:, None, :]) @ np.swapaxes(self.R, 1, 2)

    def to_gcs(self, points: np.ndarray) -> np.ndarray:
        """LCS → GCS (eq 2.10): ``points`` ``(3,)`` (one point in the LCS), ``(F, 3)`` (one point per frame) or
        ``(F, N, 3)`` / ``(1, N, 3)`` (N points per frame, or the same N in every frame), mm → ``(F, 3)`` or
        ``(F, N, 3)`` mm in the GCS."""
        p = np.asarray(points, dtype=float)
        if p.ndim == 3:
            return p @ self.R + self.O[:, None, :]
        return (p.reshape(-1, 1, 3) @ self.R)[:, 0] + self.O

    def quaternion_wxyz(self) -> np.ndarray:
        """``(F, 4)`` unit quaternions ``[w, x, y, z]`` of ``Rᵀ`` (LCS → GCS, the orientation of the segment in the
        world), with ``w >= 0``; NaN where the pose is unknown."""
        q = np.full((len(self.R), 4), np.nan)
        ok = self.valid
        if ok.any():
            q[ok] = Rotation.from_matrix(np.swapaxes(self.R[ok], 1, 2)).as_quat(scalar_first=True)
            q[ok] *= np.where(q[ok, :1] < 0, -1.0, 1.0)
        return q


def unit(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` → unit vectors along the last axis; zero-length or NaN vectors give NaN."""
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 0, v / n, np.nan)


def fit(reference: np.ndarray, measured: np.ndarray, *, min_markers: int = 3) -> tuple[Pose, np.ndarray]:
    """Least-squares rigid fit of a marker cluster, batched over frames (Söderkvist & Wedin 1993).

    ``reference`` ``(N, 3)`` mm: the markers in the LCS. ``measured`` ``(F, N, 3)`` mm: the same markers in the GCS,
    NaN where unseen. Finds, per frame, ``R`` and ``O`` minimising ``Σ |Rᵀ p'_m + O − p_m|²`` over the visible
    markers, with ``det R = +1``. Returns the :class:`Pose` and the RMS residual ``(F,)`` mm. A frame with fewer than
    ``min_markers`` visible markers, or with visible markers that are (nearly) collinear (:data:`COLLINEAR_MM`),
    gets a NaN pose and a NaN residual.
    """
    ref = np.asarray(reference, dtype=float)
    meas = np.asarray(measured, dtype=float)
    seen = np.isfinite(meas).all(axis=2)                                      # (F, N)
    w = seen.astype(float)
    count = w.sum(axis=1)                                                     # (F,)
    safe = np.where(seen[..., None], meas, 0.0)
    per = 1.0 / np.maximum(count, 1.0)[:, None]                               # no marker seen: centroids 0
    c_meas = (w[..., None] * safe).sum(axis=1) * per                          # (F, 3)
    c_ref = (w @ ref) * per                                                   # (F, 3)
    q = (ref[None] - c_ref[:, None]) * w[..., None]                           # (F, N, 3) centred LCS
    p = (safe - c_meas[:, None]) * w[..., None]                               # (F, N, 3) centred GCS
    spread = np.linalg.eigvalsh(np.einsum("fni,fnj->fij", q, q))              # ascending eigenvalues
    with np.errstate(invalid="ignore", divide="ignore"):
        off_line = np.sqrt(np.clip(spread[:, 0] + spread[:, 1], 0, None) / count)
    ok = (count >= max(min_markers, 3)) & (off_line >= COLLINEAR_MM)
    h = np.einsum("fni,fnj->fij", q, p)                                       # Σ q pᵀ
    u, _, vt = np.linalg.svd(np.where(ok[:, None, None], h, np.eye(3)))
    d = np.sign(np.linalg.det(u @ vt))
    u[:, :, 2] *= d[:, None]
    rot = u @ vt                              # maps LCS to GCS columns: p ≈ rotᵀ q, so rot is the seed's R
    origin = c_meas - np.einsum("fji,fj->fi", rot, c_ref)
    rot[~ok] = np.nan
    origin[~ok] = np.nan
    pose = Pose(rot, origin)
    with np.errstate(invalid="ignore"):
        err = np.where(seen, np.linalg.norm(pose.to_gcs(ref[None]) - safe, axis=2), 0.0)
        residual = np.sqrt((err ** 2).sum(axis=1) / count)
    residual[~ok] = np.nan
    return pose, residual
