"""The camera model: DLT ↔ 3×4 camera matrix P ↔ K, R, t, the OpenCV form, projection and undistortion.

A :class:`Camera` is the pinhole model ``x_cam = R X + t`` (X in mm, world → camera) and ``[u, v, 1] ∝ K x_cam`` (px),
with ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``, fx, fy > 0 and R a proper rotation, plus one lens model: OpenCV's
distortion coefficients ``dist`` (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1..s4[, τx, τy]]]]) on normalised coordinates,
or Marzan & Karara's DLT lens terms L12..L16 (:mod:`.dlt`). Image coordinates follow OpenCV: (0, 0) is the centre of
the top-left pixel, u points right and v down, so that the camera looks along +z with y down.

P = K [R | t] has a third row (r3, t_z) with |r3| = 1: for a point X its last homogeneous coordinate is the depth of X
in front of the camera, in mm. The DLT coefficients are the same matrix scaled so that P[2, 3] = 1 (:mod:`.dlt`).
:func:`decompose` goes back from any P (the DLT's included) by RQ decomposition, choosing the one K, R, t with positive
focal lengths and det R = +1. K keeps its skew s: a DLT fitted to real points has some. OpenCV's ``projectPoints`` and
``undistortPoints`` ignore K[0, 1], so this module applies K itself and uses cv2 only for the distortion, on
normalised coordinates; the skew is then honoured everywhere.
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np
import scipy.linalg

from mocapd.daemon.core.errors import CalibrationError

from . import dlt

log = logging.getLogger(__name__)

DIST_LENGTHS = (0, 4, 5, 8, 12, 14)
"""The lengths OpenCV accepts for distortion coefficients (0: none)."""
ROTATION_TOL = 1e-6
"""R must satisfy |RᵀR − I| ≤ this (max element) to be a rotation."""
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
"""cv2.undistortPoints stops after 5 iterations by default; iterate to convergence (on normalised coordinates)."""


def compose(K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The camera matrix P = K [R | t] (3, 4) of ``K`` (3, 3), ``R`` (3, 3) world → camera and ``t`` (3,) mm."""
    return np.asarray(K, dtype=float) @ np.column_stack([R, t])


def decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (3, 3), R (3, 3) and t (3,) of the camera matrix ``P`` (3, 4), P ∝ K [R | t], by RQ decomposition.

    K has K[2, 2] = 1 and positive focal lengths, R is a proper rotation (det +1); this choice is unique. P may have
    any scale and sign (a DLT's P[2, 3] = 1). CalibrationError when P[:, :3] is singular (not a camera)."""
    P = np.asarray(P, dtype=float)
    M = P[:, :3]
    if not np.all(np.isfinite(P)) or not abs(np.linalg.det(M)) > 1e-12 * np.abs(M).max() ** 3:
        raise CalibrationError(
            "the camera matrix's left 3×3 block is singular: these DLT coefficients do not describe a camera"
        )
    K, R = scipy.linalg.rq(M)
    signs = np.sign(np.diag(K))
    K, R = K * signs, signs[:, None] * R
    scale = K[2, 2]
    if np.linalg.det(R) < 0:
        R, scale = -R, -scale
    K = K / K[2, 2]
    t = np.linalg.solve(K, P[:, 3]) / scale
    return K, R, t


def look_at(
    camera_id: str,
    resolution: tuple[int, int],
    center_mm: np.ndarray,
    target_mm: np.ndarray,
    *,
    f_px: float,
    up: np.ndarray = (0.0, 0.0, 1.0),
    principal_point_px: np.ndarray | None = None,
    dist: np.ndarray = (),
) -> Camera:
    """A camera at ``center_mm`` (3,) looking at ``target_mm`` (3,), with the image's v axis pointing away from ``up``
    (the GCS's Z by default), focal length ``f_px`` and the principal point at the image centre unless given."""
    center, target = np.asarray(center_mm, dtype=float), np.asarray(target_mm, dtype=float)
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if not np.linalg.norm(x) > 1e-9:
        raise CalibrationError("look_at: the viewing direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    cx, cy = (np.array(resolution, dtype=float) - 1) / 2 if principal_point_px is None else principal_point_px
    K = np.array([[f_px, 0.0, cx], [0.0, f_px, cy], [0.0, 0.0, 1.0]])
    return Camera(camera_id, tuple(resolution), K, R, -R @ center, dist=np.asarray(dist, dtype=float))


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera (see the module docstring).

    ``K`` (3, 3) px; ``R`` (3, 3) world → camera; ``t_mm`` (3,): the world origin in camera coordinates;
    ``dist`` (0, 4, 5, 8, 12 or 14,) OpenCV distortion; ``lens`` (5,) Marzan & Karara's L12..L16 or None;
    ``rms_px`` the calibration's RMS residual when known. At most one of ``dist`` and ``lens`` may be non-zero.
    Raises CalibrationError when the values do not make a camera."""

    id: str
    resolution: tuple[int, int]
    K: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    dist: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    lens: np.ndarray | None = None
    rms_px: float | None = None

    def __post_init__(self) -> None:
        for name, shape in (("K", (3, 3)), ("R", (3, 3)), ("t_mm", (3,))):
            value = _readonly(getattr(self, name))
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise CalibrationError(f"camera {self.id}: {name}: expected {shape} finite numbers")
            object.__setattr__(self, name, value)
        K, R = self.K, self.R
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1 or not (K[0, 0] > 0 and K[1, 1] > 0):
            raise CalibrationError(
                f"camera {self.id}: K: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
            )
        error = np.abs(R.T @ R - np.eye(3)).max()
        if error > ROTATION_TOL:
            raise CalibrationError(f"camera {self.id}: R: not a rotation matrix (RᵀR differs from I by {error:.2g})")
        if np.linalg.det(R) < 0:
            raise CalibrationError(f"camera {self.id}: R: det R = −1, a reflection: expected a rotation (det +1)")
        dist = _readonly(self.dist)
        if dist.ndim != 1 or len(dist) not in DIST_LENGTHS or not np.all(np.isfinite(dist)):
            raise CalibrationError(
                f"camera {self.id}: dist: expected 4, 5, 8, 12 or 14 numbers in OpenCV's order "
                f"(k1, k2, p1, p2, k3, ...) or none, got {dist.tolist()}"
            )
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "_has_dist", bool(np.any(dist)))  # asked per frame: computed once
        if self.lens is not None:
            lens = _readonly(self.lens)
            if lens.shape != (5,) or not np.all(np.isfinite(lens)):
                raise CalibrationError(f"camera {self.id}: lens: expected the 5 terms L12..L16")
            if np.any(dist):
                raise CalibrationError(f"camera {self.id}: dist and lens are two lens models: give one of them")
            object.__setattr__(self, "lens", lens if np.any(lens) else None)
        w, h = self.resolution
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise CalibrationError(f"camera {self.id}: resolution: expected [width, height] in px, got {[w, h]}")

    @classmethod
    def from_dlt(
        cls,
        camera_id: str,
        resolution: tuple[int, int],
        L: np.ndarray,
        *,
        lens: np.ndarray | None = None,
        rms_px: float | None = None,
    ) -> Camera:
        """The camera of the DLT coefficients ``L`` (11,) (and lens terms L12..L16, if any)."""
        K, R, t = decompose(dlt.to_matrix(L))
        return cls(camera_id, tuple(resolution), K, R, t, lens=lens, rms_px=rms_px)

    @classmethod
    def from_opencv(
        cls,
        camera_id: str,
        resolution: tuple[int, int],
        K: np.ndarray,
        dist: np.ndarray,
        rvec: np.ndarray,
        tvec_mm: np.ndarray,
        *,
        rms_px: float | None = None,
    ) -> Camera:
        """The camera of OpenCV's model: camera matrix ``K``, ``dist``, Rodrigues ``rvec`` and ``tvec_mm``."""
        R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))
        return cls(
            camera_id,
            tuple(resolution),
            K,
            R,
            np.asarray(tvec_mm, dtype=float).ravel(),
            dist=np.asarray(dist, dtype=float).ravel(),
            rms_px=rms_px,
        )

    def opencv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """OpenCV's model of this camera: (camera matrix (3, 3), dist, rvec (3,), tvec (3,) mm). The camera matrix
        keeps the skew K[0, 1], which cv2.projectPoints ignores; Marzan & Karara lens terms have no OpenCV form."""
        if self.lens is not None:
            raise CalibrationError(
                f"camera {self.id}: its lens model is the DLT's L12..L16, which OpenCV cannot represent"
            )
        rvec, _ = cv2.Rodrigues(self.R)
        return self.K.copy(), self.dist.copy(), rvec.ravel(), self.t_mm.copy()

    @property
    def P(self) -> np.ndarray:
        """The camera matrix K [R | t] (3, 4); its last row gives the depth in mm."""
        return compose(self.K, self.R, self.t_mm)

    @property
    def dlt(self) -> np.ndarray:
        """The 11 DLT coefficients (world in mm, image in px)."""
        return dlt.from_matrix(self.P)

    @property
    def center_mm(self) -> np.ndarray:
        """The camera's centre of projection in the world, (3,) mm."""
        return -self.R.T @ self.t_mm

    @property
    def distorted(self) -> bool:
        """Whether the camera has a lens model (non-zero ``dist`` or ``lens``)."""
        return self.lens is not None or self._has_dist

    def depth_mm(self, xyz_mm: np.ndarray) -> np.ndarray:
        """The depth (N,) mm of the world points ``xyz_mm`` (N, 3) along the optical axis (> 0 in front)."""
        return np.asarray(xyz_mm, dtype=float) @ self.R[2] + self.t_mm[2]

    def project(self, xyz_mm: np.ndarray) -> np.ndarray:
        """The observed image points (N, 2) px of the world points ``xyz_mm`` (N, 3), through the lens model;
        NaN for points at or behind the camera's principal plane."""
        xc = np.asarray(xyz_mm, dtype=float) @ self.R.T + self.t_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(xc[:, 2:] > 0, xc[:, :2] / xc[:, 2:], np.nan)
        seen = np.isfinite(x).all(axis=1)
        if self._has_dist and seen.any():
            rays = np.column_stack([x[seen], np.ones(seen.sum())])
            x[seen] = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), np.eye(3), self.dist)[0].reshape(-1, 2)
        uv = x @ self.K[:2, :2].T + self.K[:2, 2]
        if self.lens is not None:
            uv = dlt.apply_lens(uv, self.K[:2, 2], self.lens)
        return uv

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """The ideal (pinhole) image points (N, 2) px of the observed ``uv`` (N, 2) px; NaN stays NaN."""
        uv = np.asarray(uv, dtype=float)
        if self.lens is not None:
            return uv + dlt.lens_offset(uv, self.K[:2, 2], self.lens)
        if not self._has_dist:
            return uv.copy()
        seen = np.isfinite(uv).all(axis=1)
        out = np.full_like(uv, np.nan)
        if seen.any():
            x = self.normalize(uv[seen])
            x = cv2.undistortPoints(x.reshape(-1, 1, 2), np.eye(3), self.dist, criteria=_UNDISTORT_CRITERIA).reshape(
                -1, 2
            )
            out[seen] = x @ self.K[:2, :2].T + self.K[:2, 2]
        return out

    def normalize(self, uv: np.ndarray) -> np.ndarray:
        """Normalised image coordinates K⁻¹ [u, v, 1] (N, 2) of pixel coordinates ``uv`` (N, 2) (skew included)."""
        uv = np.asarray(uv, dtype=float)
        y = (uv[:, 1] - self.K[1, 2]) / self.K[1, 1]
        x = (uv[:, 0] - self.K[0, 2] - self.K[0, 1] * y) / self.K[0, 0]
        return np.column_stack([x, y])
