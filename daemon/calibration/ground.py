"""The world frame of a wand calibration: an L-frame on the floor, or the frame of an earlier calibration.

An L-frame (or T) is 3 or more markers of known geometry, given as their centres in the GCS (mm): mocapd's GCS has
Z up, Y anterior and X to the right (DESIGN.md), so an L-frame laid with its long arm pointing forward has markers at
(0, 0, r), (0, y, r), (x, 0, r) ... with r the marker radius. Its pairwise distances must all differ (by more than
:data:`MATCH_MM`), so that which triangulated point is which marker follows from the distances alone.

In every L-frame frame the markers are triangulated by the correspondence stage (:mod:`..reconstruct.correspond`)
and matched to the geometry by their distances; the median over the frames of each marker's position is fitted to the
geometry (:func:`mocapd.daemon.stages.model.rigid.fit`, a proper rotation), and the cameras are moved into that frame.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging

import numpy as np

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import Camera
from mocapd.daemon.stages.model import rigid
from mocapd.daemon.stages.reconstruct.correspond import Reconstructor

log = logging.getLogger(__name__)

MATCH_MM = 10.0
"""Triangulated points match the L-frame when every pairwise distance is within this of the geometry's (mm)."""
MAX_POINTS = 8
"""An L-frame frame with more triangulated points than this is left out (too many assignments to try)."""
DEFAULT_LFRAME_MM = ((0.0, 0.0, 7.0), (400.0, 0.0, 7.0), (0.0, 300.0, 7.0), (0.0, 750.0, 7.0))
"""The default L-frame's marker centres in the GCS, mm: the corner at the origin, the short arm along +X (right),
the long arm along +Y (anterior), 7 mm up (the marker radius). Its six distances are all different."""


@dataclasses.dataclass(frozen=True, eq=False)
class Grounding:
    """The ground frame found: ``cameras`` moved into it, ``markers_mm`` (N, 3) the L-frame's markers measured in the
    new frame, ``residual_mm`` the RMS distance from the geometry, ``frames`` the frames in which it was found."""

    cameras: list[Camera]
    markers_mm: np.ndarray
    residual_mm: float
    frames: int


def transform(cameras: list[Camera], R: np.ndarray, O: np.ndarray) -> list[Camera]:
    """``cameras`` in a new world frame, given the old frame's pose in it as the seed's R (new → old axes) and
    origin O: a point's old coordinates are ``Rᵀ p_new + O``."""
    return [dataclasses.replace(c, R=c.R @ R.T, t_mm=c.R @ O + c.t_mm) for c in cameras]


def fit_frame(reference_mm: np.ndarray, measured_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rigid fit of points ``measured_mm`` (N, 3) in the old frame to the same points ``reference_mm`` (N, 3)
    in the new one: R (3, 3), O (3,) as :func:`transform` takes them, and each point's residual (N,) mm."""
    pose, _ = rigid.fit(np.asarray(reference_mm, dtype=float), np.asarray(measured_mm, dtype=float)[None])
    if not pose.valid[0]:
        raise CalibrationError("the reference points are collinear or fewer than 3: they fix no frame")
    R, O = pose.R[0], pose.O[0]
    return R, O, np.linalg.norm(pose.to_gcs(np.asarray(reference_mm)[None])[0] - measured_mm, axis=1)


def _distances(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points[..., :, None, :] - points[..., None, :, :], axis=-1)


def match(points_mm: np.ndarray, geometry_mm: np.ndarray) -> np.ndarray | None:
    """The row of ``points_mm`` (K, 3) that is each marker of ``geometry_mm`` (N, 3), or None when no assignment
    has all its distances within :data:`MATCH_MM`."""
    n = len(geometry_mm)
    if len(points_mm) < n or len(points_mm) > MAX_POINTS:
        return None
    options = np.array(list(itertools.permutations(range(len(points_mm)), n)))  # (P, N)
    error = np.abs(_distances(points_mm[options]) - _distances(geometry_mm)[None]).max(axis=(1, 2))
    best = int(np.argmin(error))
    return options[best] if error[best] <= MATCH_MM else None


def lframe(cameras: list[Camera], centroids: list[list[np.ndarray]], geometry_mm: np.ndarray) -> Grounding:
    """The cameras moved to the L-frame's GCS, from its observed centroids ``[f][c]`` (n, 2) px (module
    docstring). CalibrationError when the L-frame is found in no frame."""
    geometry = np.asarray(geometry_mm, dtype=float)
    if geometry.ndim != 2 or geometry.shape[1] != 3 or len(geometry) < 3:
        raise CalibrationError(f"L-frame: expected 3 or more markers (x, y, z mm), got shape {geometry.shape}")
    d = _distances(geometry)[np.triu_indices(len(geometry), 1)]
    if np.min(np.abs(d[:, None] - d[None])[np.triu_indices(len(d), 1)], initial=np.inf) <= MATCH_MM:
        raise CalibrationError(
            f"L-frame: two of its marker distances differ by {MATCH_MM} mm or less: the markers cannot be told apart"
        )
    reconstructor = Reconstructor(Calibration(tuple(cameras)))
    found = []
    for frame in centroids:
        points = reconstructor.process(
            [c.undistort(np.asarray(uv, dtype=float).reshape(-1, 2)) for c, uv in zip(cameras, frame)]
        ).points_mm
        rows = match(points, geometry)
        if rows is not None:
            found.append(points[rows])
    if not found:
        raise CalibrationError(
            f"L-frame: its {len(geometry)} markers were not found in any of the {len(centroids)} "
            f"frames (no {len(geometry)} points seen by two or more cameras with its distances, "
            f"within {MATCH_MM} mm)"
        )
    measured = np.median(np.array(found), axis=0)
    R, O, residuals = fit_frame(geometry, measured)
    moved = transform(cameras, R, O)
    log.info(
        "L-frame found in %d of %d frames, RMS %.2f mm from its geometry",
        len(found),
        len(centroids),
        np.sqrt(np.mean(residuals**2)),
    )
    markers = (measured - O) @ R.T
    return Grounding(moved, markers, float(np.sqrt(np.mean(residuals**2))), len(found))
