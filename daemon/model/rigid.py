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
        world), with ``w >= 0``; NaN where the pose is unknown. Shepperd's method, as SciPy's
        ``Rotation.from_matrix``, for all frames at once: of the four ways to build the quaternion from the matrix's
        entries, each frame takes the one whose pivot (4 w², 4 x², 4 y² or 4 z²) is largest."""
        candidates = (self.R.reshape(-1, 9) @ _SHEPPERD + _SHEPPERD_ONE).reshape(-1, 4, 4)   # (F, pivot, wxyz)
        pivot = np.argmax(candidates[:, _PIVOT_AXIS, _PIVOT_AXIS], axis=1)
        q = candidates[np.arange(len(candidates)), pivot]
        with np.errstate(invalid="ignore", divide="ignore"):
            q *= np.where(q[:, :1] < 0, -1.0, 1.0) / np.sqrt(np.einsum("fi,fi->f", q, q))[:, None]
        q[~self.valid] = np.nan
        return q


def _shepperd_tables() -> tuple[np.ndarray, np.ndarray]:
    """The linear maps of Shepperd's method (:meth:`Pose.quaternion_wxyz`): ``R.reshape(9) @ A + b`` (16,) holds,
    for each pivot w, x, y, z in turn, the quaternion ``q = [w, x, y, z]`` of ``M = Rᵀ`` times four times its pivot:
    with the pivot w, ``4 w q = [1 + tr M, M21 − M12, M02 − M20, M10 − M01]``; with the pivot x, ``4 x q = [M21 −
    M12, 1 + M00 − M11 − M22, M01 + M10, M02 + M20]``; and so on round x, y, z."""
    A, b = np.zeros((9, 4, 4)), np.zeros((4, 4))
    m = lambda i, j: 3 * j + i  # noqa: E731   (M_ij = R_ji, at R.reshape(9)[3 j + i])
    b[0, 0] = 1.0
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        A[m(i, i), 0, 0] = 1.0                                     # w pivot: 1 + tr M
        A[m(k, j), 0, 1 + i], A[m(j, k), 0, 1 + i] = 1.0, -1.0     # and (M_kj − M_jk) for the i-th of x, y, z
        b[1 + i, 1 + i] = 1.0                                      # pivot i: 1 + 2 M_ii − tr M
        A[[m(i, i), m(j, j), m(k, k)], 1 + i, 1 + i] = 1.0, -1.0, -1.0
        A[m(k, j), 1 + i, 0], A[m(j, k), 1 + i, 0] = 1.0, -1.0     # w: M_kj − M_jk
        A[m(i, j), 1 + i, 1 + j] = A[m(j, i), 1 + i, 1 + j] = 1.0  # j: M_ij + M_ji
        A[m(i, k), 1 + i, 1 + k] = A[m(k, i), 1 + i, 1 + k] = 1.0  # k: M_ik + M_ki
    return A.reshape(9, 16), b.reshape(16)


_SHEPPERD, _SHEPPERD_ONE = _shepperd_tables()
_PIVOT_AXIS = np.arange(4)
_ONES = np.ones(3)
"""``points @ _ONES`` is not finite where a point (..., 3) has a coordinate that is not."""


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
    seen = np.isfinite(meas @ _ONES)                                          # (F, N)
    w = seen.astype(float)
    count = w.sum(axis=1)                                                     # (F,)
    per = 1.0 / np.maximum(count, 1.0)                                        # no marker seen: centroids 0
    safe = np.where(seen[..., None], meas, 0.0)
    c_meas = (w[:, None] @ safe)[:, 0] * per[:, None]                         # (F, 3)
    c_ref = (w @ ref) * per[:, None]                                          # (F, 3)
    q = (ref - c_ref[:, None]) * w[..., None]                                 # (F, N, 3) centred LCS, 0 where unseen
    # Σ q qᵀ and Σ q pᵀ in one product; p need not be centred, as Σ q = 0.
    moments = np.swapaxes(q, 1, 2) @ np.concatenate([q, safe], axis=2)        # (F, 3, 6)
    spread = np.linalg.eigvalsh(moments[:, :, :3])                            # ascending eigenvalues
    # The markers' RMS distance from their best-fit line is √((λ₀ + λ₁) / count).
    bad = (count < max(min_markers, 3)) | ~((spread[:, 0] + spread[:, 1]) * per >= COLLINEAR_MM ** 2)
    h = moments[:, :, 3:]                                                     # Σ q pᵀ
    h[bad] = np.eye(3)
    u, _, vt = np.linalg.svd(h)
    rot = u @ vt                              # maps LCS to GCS columns: p ≈ rotᵀ q, so rot is the seed's R
    mirrored = np.linalg.det(rot) < 0                                         # a reflection: flip the last axis
    if mirrored.any():
        rot[mirrored] -= 2 * u[mirrored, :, 2:] * vt[mirrored, 2:, :]
    origin = c_meas - (c_ref[:, None] @ rot)[:, 0]
    rot[bad] = np.nan
    origin[bad] = np.nan
    error = ref @ rot + origin[:, None] - safe                                # (F, N, 3) where seen
    residual = np.sqrt(np.einsum("fn,fni,fni->f", w, error, error) * per)    # NaN where there is no fit
    return Pose(rot, origin), residual
