"""The calibration wand and its samples: which centroid of a camera is which wand marker, frame by frame.

A wand is a rigid bar with 2 or 3 collinear markers at known positions along it (``offsets_mm``); its length is the
distance between the end markers. In one camera's frame the wand's markers are labelled when the camera saw exactly
as many centroids as the wand has markers and, for 3 markers, they lie on a line (perspective keeps lines straight,
and the ends are the two centroids furthest apart; :data:`COLLINEAR_PX`). The ends are told apart by the middle
marker when it is off-centre (more than :data:`ASYMMETRY` of the length): the end nearer it in the image is the end
nearer it on the wand (foreshortening changes the ratio of the two segments by far less than a 150 : 350 wand's).
A 2-marker wand, or a symmetric 3-marker one, is *ambiguous*: the ends are labelled in an arbitrary order, which
:mod:`.extrinsics` resolves from the epipolar geometry (a *flip* swaps the end labels of one camera in one frame).

A camera-frame with any other number of centroids, or with 3 centroids off a line, is left out (NaN): a stray
reflection, a marker out of view or two merged markers.

Samples (:class:`WandSamples`): ``uv`` (F, C, M, 2) the observed centroids (px) by marker, NaN where the camera-frame
is left out, for F frames, C cameras and M markers.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging

import numpy as np

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.cameras import Camera

log = logging.getLogger(__name__)

COLLINEAR_PX = 3.0
"""The middle centroid of a 3-marker wand must lie within this (px, undistorted) of the line through the ends."""
ASYMMETRY = 0.1
"""A middle marker further than this fraction of the length from the wand's centre tells the ends apart."""
DEFAULT_OFFSETS_MM = (0.0, 150.0, 500.0)
"""The default wand's marker positions along it, mm (what the simulator waves, and ``calibrate-wand`` assumes)."""


@dataclasses.dataclass(frozen=True)
class Wand:
    """``offsets_mm``: the markers' positions along the wand (2 or 3, increasing, mm)."""

    offsets_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        s = np.asarray(self.offsets_mm, dtype=float)
        if len(s) not in (2, 3) or not np.all(np.isfinite(s)) or not np.all(np.diff(s) > 0):
            raise CalibrationError(
                f"wand: expected 2 or 3 increasing marker positions along it (mm), got {list(self.offsets_mm)}"
            )

    @property
    def length_mm(self) -> float:
        """The distance between the end markers, mm."""
        return float(self.offsets_mm[-1] - self.offsets_mm[0])

    @property
    def n_markers(self) -> int:
        return len(self.offsets_mm)

    @property
    def ambiguous(self) -> bool:
        """Whether a camera cannot tell the ends apart (see the module docstring)."""
        if self.n_markers == 2:
            return True
        centre = (self.offsets_mm[0] + self.offsets_mm[2]) / 2
        return abs(self.offsets_mm[1] - centre) <= ASYMMETRY * self.length_mm

    @property
    def points_mm(self) -> np.ndarray:
        """(M, 3) mm: the markers in the wand's own frame (along its x axis)."""
        return np.column_stack([self.offsets_mm, np.zeros((self.n_markers, 2))])

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every pair of markers: first (P,), second (P,) marker index, their distance (P,) mm."""
        return pairs(self.points_mm)


@dataclasses.dataclass(frozen=True, eq=False)
class Board:
    """A rigid target whose markers are identified in every image by a detector, as a ChArUco board's corners are:
    ``points_mm`` (M, 3) their positions on the board, mm. Its length is the distance between its first and last
    markers; it is never ambiguous."""

    points_mm: np.ndarray
    ambiguous = False

    @property
    def n_markers(self) -> int:
        return len(self.points_mm)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.points_mm[-1] - self.points_mm[0]))

    @property
    def pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return pairs(self.points_mm)


def pairs(points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pair of the markers ``points_mm`` (M, 3): first (P,), second (P,) marker index, their distance (P,)."""
    a, b = np.array(list(itertools.combinations(range(len(points_mm)), 2))).T
    return a, b, np.linalg.norm(points_mm[b] - points_mm[a], axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class WandSamples:
    """Labelled samples of a ``target`` (a :class:`Wand` or a :class:`Board`): ``uv`` (F, C, M, 2) px observed, NaN
    where unseen or unusable; ``frames`` (F,) the frame numbers; ``camera_ids`` (C,)."""

    target: Wand | Board
    camera_ids: tuple[str, ...]
    frames: np.ndarray
    uv: np.ndarray

    @property
    def observed(self) -> np.ndarray:
        """(F, C, M) bool: the markers each camera saw in each frame."""
        return np.isfinite(self.uv).all(axis=3)

    @property
    def seen(self) -> np.ndarray:
        """(F, C) bool: the camera-frames in which the camera saw any of the target's markers."""
        return self.observed.any(axis=2)


def label(wand: Wand, cameras: list[Camera], frames: np.ndarray, centroids: list[list[np.ndarray]]) -> WandSamples:
    """The labelled samples of the observed ``centroids[f][c]`` (n, 2) px of ``cameras`` over ``frames`` (F,)."""
    F, C, M = len(frames), len(cameras), wand.n_markers
    uv = np.full((F, C, M, 2), np.nan)
    for c, camera in enumerate(cameras):
        uv[:, c] = label_camera(wand, camera, [centroids[f][c] for f in range(F)])
    samples = WandSamples(wand, tuple(c.id for c in cameras), np.asarray(frames), uv)
    log.info("wand samples: %s", ", ".join(f"{i} {n}" for i, n in zip(samples.camera_ids, samples.seen.sum(axis=0))))
    return samples


def label_camera(wand: Wand, camera: Camera, centroids: list[np.ndarray]) -> np.ndarray:
    """(F, M, 2) px: one camera's observed ``centroids[f]`` (n, 2) px of F frames, labelled as the wand's M markers
    (NaN where the frame is left out; module docstring)."""
    M = wand.n_markers
    uv = np.full((len(centroids), M, 2), np.nan)
    rows = [f for f in range(len(centroids)) if len(centroids[f]) == M]
    if not rows:
        return uv
    observed = np.stack([np.asarray(centroids[f], dtype=float) for f in rows])  # (K, M, 2)
    order, ok = _order(wand, camera.undistort(observed.reshape(-1, 2)).reshape(observed.shape))
    picked = np.take_along_axis(observed, order[..., None], axis=1)
    uv[np.array(rows)[ok]] = picked[ok]
    return uv


def _order(wand: Wand, ideal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For K camera-frames of M undistorted centroids ``ideal`` (K, M, 2) px: the centroid index of each marker
    (K, M) and whether the frame is usable (K,)."""
    K = len(ideal)
    if wand.n_markers == 2:
        return np.tile([0, 1], (K, 1)), np.ones(K, bool)
    d = np.linalg.norm(ideal[:, :, None] - ideal[:, None], axis=3)  # (K, 3, 3)
    i, j = np.unravel_index(np.argmax(d.reshape(K, 9), axis=1), (3, 3))  # the ends: the farthest pair
    ends = np.sort(np.column_stack([i, j]), axis=1)
    middle = 3 - i - j
    rows = np.arange(K)
    a, b, m = ideal[rows, ends[:, 0]], ideal[rows, ends[:, 1]], ideal[rows, middle]
    axis = b - a
    span = np.linalg.norm(axis, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        off = np.abs(axis[:, 0] * (m - a)[:, 1] - axis[:, 1] * (m - a)[:, 0]) / span
        along = np.einsum("ki,ki->k", m - a, axis) / span**2
    ok = (span > 0) & (off <= COLLINEAR_PX) & (along > 0) & (along < 1)
    s = np.asarray(wand.offsets_mm)
    near_first = (s[1] - s[0]) < (s[2] - s[1])  # the wand's marker 0 is the end nearer the middle one
    a_near = along < 0.5  # in the image, end a is nearer the middle centroid
    first = np.where(a_near == near_first, ends[:, 0], ends[:, 1])
    last = np.where(a_near == near_first, ends[:, 1], ends[:, 0])
    return np.column_stack([first, middle, last]), ok
