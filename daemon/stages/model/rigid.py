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

from . import _rigidfit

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
        ``Rotation.from_matrix``: of the four ways to build the quaternion from the matrix's entries, each frame
        takes the one whose pivot (4 w², 4 x², 4 y² or 4 z²) is largest. One call in C (``_rigidfit.c``): as numpy
        it was six calls, a fifth of a pose message's time."""
        R = np.ascontiguousarray(self.R, dtype=float)
        O = np.ascontiguousarray(self.O, dtype=float)
        return np.frombuffer(_rigidfit.quaternions(R, O)).reshape(-1, 4)


def unit(v: np.ndarray) -> np.ndarray:
    """``(..., 3)`` → unit vectors along the last axis; zero-length or NaN vectors give NaN."""
    with np.errstate(invalid="ignore", divide="ignore"):
        n = np.linalg.norm(v, axis=-1, keepdims=True)
        return np.where(n > 0, v / n, np.nan)


def fit(reference: np.ndarray, measured: np.ndarray, *, min_markers: int = 3) -> tuple[Pose, np.ndarray]:
    """Least-squares rigid fit of a marker cluster, batched over frames (Horn 1987's closed form by unit quaternions:
    the optimum of Söderkvist & Wedin 1993's SVD, always a proper rotation).

    ``reference`` ``(N, 3)`` mm: the markers in the LCS (finite). ``measured`` ``(F, N, 3)`` mm: the same markers in
    the GCS, NaN where unseen. Finds, per frame, ``R`` and ``O`` minimising ``Σ |Rᵀ p'_m + O − p_m|²`` over the
    visible markers, with ``det R = +1``. Returns the :class:`Pose` and the RMS residual ``(F,)`` mm. A frame with
    fewer than ``min_markers`` (and 3) visible markers, or with visible markers that are (nearly) collinear (their
    RMS distance from their best-fit line, from the eigenvalues of their centred scatter ``Σ q qᵀ``, below
    :data:`COLLINEAR_MM`), gets a NaN pose and a NaN residual.

    Per frame: the visible markers' centroids are taken out, and the top eigenvector of Horn's symmetric 4×4 matrix
    of ``Σ q pᵀ`` (q in the LCS, p in the GCS, both centred) is the unit quaternion of ``Rᵀ``. The loop over frames
    is in C (``_rigidfit.c``, one pass, the 3×3 and 4×4 eigenproblems by cyclic Jacobi, without the interpreter
    lock): the daemon fits 8 segments twice per frame set, where NumPy's many small calls on a handful of markers
    cost more than the arithmetic.
    """
    ref = np.ascontiguousarray(reference, dtype=float)
    meas = np.ascontiguousarray(measured, dtype=float)
    if ref.ndim != 2 or ref.shape[1] != 3 or meas.ndim != 3 or meas.shape[1:] != ref.shape:
        raise ValueError(f"fit: reference must be (N, 3) and measured (F, N, 3) mm, not {ref.shape} and {meas.shape}")
    F = len(meas)
    out = np.frombuffer(_rigidfit.fit(ref, meas, min_markers, COLLINEAR_MM))  # R, O, residual, field by field
    return Pose(out[: 9 * F].reshape(F, 3, 3), out[9 * F : 12 * F].reshape(F, 3)), out[12 * F :]
