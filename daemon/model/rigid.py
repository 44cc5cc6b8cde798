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
        pivot = np.argmax(candidates.reshape(-1, 16)[:, ::5], axis=1)                     # the diagonal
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


def _horn_tables() -> tuple[np.ndarray, np.ndarray]:
    """The linear maps of :func:`fit`: ``S.reshape(9) @ H`` (16,) is Horn's symmetric matrix N (4, 4) of
    ``S = Σ q pᵀ`` (q in the LCS, p in the GCS), whose top eigenvector is the unit quaternion ``[w, x, y, z]`` of the
    rotation Q maximising ``Σ p · Q q``; and ``(u uᵀ).reshape(16) @ T`` (9,) is ``Qᵀ``, the seed's R, of the unit
    quaternion u."""
    H = np.zeros((3, 3, 4, 4))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        H[i, i, 0, 0] = 1.0                                                   # N00 = Sxx + Syy + Szz
        H[i, i, 1 + i, 1 + i], H[j, j, 1 + i, 1 + i], H[k, k, 1 + i, 1 + i] = 1.0, -1.0, -1.0   # Nii = Sii − Sjj − Skk
        for a, b in ((0, 1 + i), (1 + i, 0)):                                 # N0i = Sjk − Skj
            H[j, k, a, b], H[k, j, a, b] = 1.0, -1.0
        for a, b in ((1 + i, 1 + j), (1 + j, 1 + i)):                         # Nij = Sij + Sji
            H[i, j, a, b] = H[j, i, a, b] = 1.0
    T = np.zeros((4, 4, 3, 3))                                                # Q from u = (w, x, y, z), then R = Qᵀ
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        T[0, 0, i, i] = T[1 + i, 1 + i, i, i] = 1.0                           # Qii = w² + i² − j² − k²
        T[1 + j, 1 + j, i, i] = T[1 + k, 1 + k, i, i] = -1.0
        T[1 + i, 1 + j, j, i] = T[1 + j, 1 + i, j, i] = 1.0                   # Qij = 2 (i j − w k), so R_ji
        T[0, 1 + k, j, i] = T[1 + k, 0, j, i] = -1.0
        T[1 + i, 1 + j, i, j] = T[1 + j, 1 + i, i, j] = 1.0                   # Qji = 2 (i j + w k), so R_ij
        T[0, 1 + k, i, j] = T[1 + k, 0, i, j] = 1.0
    return H.reshape(9, 16), T.reshape(16, 9)


_HORN, _ROTATION = _horn_tables()
_ONES = np.ones(3)
"""``points @ _ONES`` is not finite where a point (..., 3) has a coordinate that is not."""


def unit(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` → unit vectors along the last axis; zero-length or NaN vectors give NaN."""
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 0, v / n, np.nan)


def fit(reference: np.ndarray, measured: np.ndarray, *, min_markers: int = 3) -> tuple[Pose, np.ndarray]:
    """Least-squares rigid fit of a marker cluster, batched over frames (Horn 1987's closed form by unit quaternions:
    the optimum of Söderkvist & Wedin 1993's SVD, always a proper rotation).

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
    # One batched symmetric eigenproblem answers both questions. Horn's 4×4 matrix of Σ q pᵀ: its top eigenvector is
    # the quaternion of the best rotation (a proper one, with no reflection to mend). Σ q qᵀ, padded to 4×4: its
    # eigenvalues are its own three and 0, and the markers' RMS distance from their best-fit line is
    # √((λ₀ + λ₁) / count), the three less the largest.
    F = len(q)
    problems = np.zeros((2, F, 4, 4))
    problems[0] = (moments[:, :, 3:].reshape(F, 9) @ _HORN).reshape(F, 4, 4)
    problems[1, :, :3, :3] = moments[:, :, :3]
    values, vectors = np.linalg.eigh(problems)
    off_line2 = (values[1].sum(axis=1) - values[1, :, 3]) * per
    bad = (count < max(min_markers, 3)) | ~(off_line2 >= COLLINEAR_MM ** 2)
    best = vectors[0, :, :, 3]                                               # (F, 4) unit quaternions w, x, y, z
    rot = ((best[:, :, None] * best[:, None, :]).reshape(F, 16) @ _ROTATION).reshape(F, 3, 3)
    origin = c_meas - (c_ref[:, None] @ rot)[:, 0]
    rot[bad] = np.nan
    origin[bad] = np.nan
    error = ref @ rot + origin[:, None] - safe                                # (F, N, 3) where seen
    residual = np.sqrt(np.einsum("fn,fni,fni->f", w, error, error) * per)    # NaN where there is no fit
    return Pose(rot, origin), residual
