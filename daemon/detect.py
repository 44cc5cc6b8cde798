"""Marker detection: a camera frame → sub-pixel marker centroids. Runs in each camera's own thread; pixels go no
further (DESIGN.md, "Data flow").

The method, chosen for speed (``bench/bench_detect.py``):

1. Candidates on every second row (a strided view, no copy), thresholded and traced with ``cv2.findContours``,
   whose bounding boxes, grown to the rows between, hold the blobs. A marker of 4 px or more always crosses a
   sampled row above the threshold.
2. All boxes are gathered at once, in full resolution, into one ``(N, S, S)`` array, where the pixels above the
   threshold weigh ``I − threshold`` (pixels of static-reflection masks weigh 0).
   The intensity-weighted centroid, the area, the equivalent diameter and the roundness (√(λ₂/λ₁) of the weighted
   second moments) follow from the moments, vectorised.
3. A blob much longer than wide is two markers merged: it is split in two by a weighted 2-means along its long
   axis, and both halves are flagged ``SPLIT``. A blob touching the image edge is flagged ``EDGE`` (its centroid
   is pulled inwards) and never split. Blobs outside the size limits, or not round enough to be one or two markers, are dropped.
4. Centroids are undistorted with the camera's calibration before they leave the camera thread.

Pixel (u, v) has its centre at integer coordinates (OpenCV).
"""

from __future__ import annotations

import dataclasses
import enum
import logging

import cv2
import numpy as np

from . import config
from .calibration.cameras import Camera
from .errors import CalibrationError

log = logging.getLogger(__name__)


class Flag(enum.IntFlag):
    """Per-centroid flags."""
    EDGE = 1
    """The blob touches the image border (or comes within a pixel of it): its centroid may be biased inwards."""
    SPLIT = 2
    """One of two centroids split from a merged blob: less accurate than an isolated marker."""


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    threshold_dn: int = config.setting(40, ge=1, le=254)
    """Pixels brighter than this belong to a marker; they weigh their brightness above it."""
    min_diameter_px: float = config.setting(2.0, gt=0)
    max_diameter_px: float = config.setting(40.0, gt=0)
    min_roundness: float = config.setting(0.7, ge=0, le=1)
    """A blob rounder than this (√(λ₂/λ₁)) is one marker; below it, one of two merged markers is assumed."""
    min_split_roundness: float = config.setting(0.3, ge=0, le=1)
    """A blob less round than this is neither one marker nor two: it is dropped (a streak, a cable)."""


@dataclasses.dataclass(frozen=True, eq=False)
class Centroids:
    """The markers of one frame of one camera: ``uv_px`` ``(N, 2)`` undistorted (pinhole) image coordinates,
    ``raw_px`` ``(N, 2)`` as observed, ``area_px`` ``(N,)`` pixels above the threshold, ``diameter_px`` ``(N,)``
    (of a disk of that area), ``roundness`` ``(N,)`` in [0, 1], ``flags`` ``(N,)`` :class:`Flag` bits; and the
    frame's identity and timing, as in :class:`mocapd.drivers.camera.Frame`."""

    camera_id: str
    frame_id: int
    trigger_index: int | None
    t_device_ns: int
    t_host_ns: int
    uv_px: np.ndarray
    raw_px: np.ndarray
    area_px: np.ndarray
    diameter_px: np.ndarray
    roundness: np.ndarray
    flags: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_px)


class Detector:
    """The detection stage of one camera: ``process(frame) -> Centroids``.

    ``camera`` (its calibration) undistorts the centroids; without one they are passed on as observed. ``mask`` is an
    ``(H, W)`` bool array, True where static reflections are to be ignored (see :func:`reflection_mask`)."""

    def __init__(self, settings: DetectorConfig = DetectorConfig(), *, camera: Camera | None = None,
                 mask: np.ndarray | None = None):
        self.settings = settings
        self.camera = camera
        self.mask = None if mask is None else np.ascontiguousarray(mask, dtype=bool)
        self._keep = None if mask is None else (~self.mask).astype(np.uint8)
        self._keep_rows = None if mask is None else self._keep[::2]

    def process(self, frame) -> Centroids:
        """Centroids of ``frame`` (a :class:`mocapd.drivers.camera.Frame`)."""
        raw, area, diameter, roundness, flags = self.blobs(frame.pixels)
        uv = self.camera.undistort(raw) if self.camera is not None else raw
        return Centroids(frame.camera_id, frame.frame_id, frame.trigger_index, frame.t_device_ns, frame.t_host_ns,
                         uv, raw, area, diameter, roundness, flags)

    def blobs(self, pixels: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(raw_px (N, 2), area (N,), diameter (N,), roundness (N,), flags (N,))`` of the ``(H, W)`` uint8 image."""
        s = self.settings
        h, w = pixels.shape
        if self.mask is not None and self.mask.shape != (h, w):
            raise CalibrationError(f"detector: the mask is {self.mask.shape[::-1]} px, the frame {w}×{h}")
        boxes = self._candidates(pixels)
        weight = _gather(pixels, boxes, s.threshold_dn, self._keep)
        if not len(boxes):
            empty = np.zeros(0)
            return np.zeros((0, 2)), empty, empty, empty, np.zeros(0, np.uint8)
        y0, y1, x0, x1 = boxes.T
        local_centres, roundness, axis = _moments(weight)
        centres = local_centres + np.column_stack([x0, y0])
        area = np.count_nonzero(weight, axis=(1, 2)).astype(float)
        edge = (x0 == 0) | (y0 == 0) | (x1 == w) | (y1 == h)
        diameter = 2 * np.sqrt(area / np.pi)
        ok = (area > 0) & (diameter >= s.min_diameter_px) & (diameter <= s.max_diameter_px)
        plausible = ok & (roundness >= s.min_split_roundness)
        single = plausible & ((roundness >= s.min_roundness) | edge)     # a cut blob is not round, yet one
        merged = plausible & ~single
        flags = edge.astype(np.uint8) * np.uint8(Flag.EDGE)
        out = [centres[single], area[single], diameter[single], roundness[single], flags[single]]
        if merged.any():
            halves, areas = _split(weight[merged], local_centres[merged], axis[merged])
            halves += np.tile(np.column_stack([x0, y0])[merged], (2, 1))
            out = [np.concatenate([a, b]) for a, b in zip(out, (
                halves, areas, 2 * np.sqrt(areas / np.pi), np.tile(roundness[merged], 2),
                np.tile(flags[merged], 2) | np.uint8(Flag.SPLIT)))]
        return tuple(out)

    def _candidates(self, pixels: np.ndarray) -> np.ndarray:
        """``(N, 4)`` boxes ``(y0, y1, x0, x1)`` (ends exclusive) of the blobs, found on every second row."""
        h, w = pixels.shape
        rows = pixels[::2]                                       # a view: OpenCV takes the row stride as it is
        if self._keep is not None:
            rows = rows * self._keep_rows
        _, binary = cv2.threshold(rows, self.settings.threshold_dn, 255, cv2.THRESH_BINARY)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        if not contours:
            return np.zeros((0, 4), int)
        points = np.concatenate(contours).reshape(-1, 2)
        starts = np.cumsum([0] + [len(c) for c in contours[:-1]])
        lo, hi = np.minimum.reduceat(points, starts), np.maximum.reduceat(points, starts)
        # A round blob's widest row may be an unsampled one: one pixel more on each side, and one row between
        # the sampled rows (the next sampled ones are dark).
        x0, y0 = np.maximum(lo[:, 0] - 1, 0), np.maximum(2 * lo[:, 1] - 1, 0)
        x1, y1 = np.minimum(hi[:, 0] + 2, w), np.minimum(2 * hi[:, 1] + 2, h)
        big = np.maximum(x1 - x0, y1 - y0) > 2 * self.settings.max_diameter_px + 4
        return np.column_stack([y0, y1, x0, x1])[~big]


def _gather(pixels: np.ndarray, boxes: np.ndarray, threshold: int, keep: np.ndarray | None) -> np.ndarray:
    """``(N, S, S)`` uint8: each box's pixels above ``threshold`` minus it, from the box's corner; zero outside
    the box and where ``keep`` (``(H, W)`` uint8, 0 under the reflection mask) is 0."""
    if not len(boxes):
        return np.zeros((0, 1, 1), np.uint8)
    y0, y1, x0, x1 = boxes.T
    size = int(max((y1 - y0).max(), (x1 - x0).max()))
    weight = np.zeros((len(boxes), size, size), np.uint8)
    for i, (a, b, c, d) in enumerate(boxes.tolist()):     # a slice copy per box beats one fancy-index gather
        weight[i, :b - a, :d - c] = pixels[a:b, c:d]
        if keep is not None:
            weight[i, :b - a, :d - c] *= keep[a:b, c:d]
    flat = weight.reshape(len(boxes), -1)
    cv2.subtract(flat, threshold, dst=flat)                   # saturates at 0
    return weight


def _moments(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Weighted centroids ``(N, 2)`` (u, v from each patch's corner), roundness ``(N,)`` (√(λ₂/λ₁) of the weighted
    second moments) and unit long axes ``(N, 2)`` of ``(N, S, S)`` weights."""
    steps = np.arange(weight.shape[1], dtype=np.float64)
    col, row = weight.sum(axis=1, dtype=np.float64), weight.sum(axis=2, dtype=np.float64)    # (N, S)
    m0 = col.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cu, cv = col @ steps / m0, row @ steps / m0
        suu = col @ steps ** 2 / m0 - cu ** 2
        svv = row @ steps ** 2 / m0 - cv ** 2
        suv = np.einsum("nij,i,j->n", weight, steps, steps, dtype=np.float64) / m0 - cu * cv
        half_gap = np.sqrt(((suu - svv) / 2) ** 2 + suv ** 2)
        mean = (suu + svv) / 2
        roundness = np.sqrt(np.clip((mean - half_gap) / (mean + half_gap), 0.0, 1.0))
        angle = 0.5 * np.arctan2(2 * suv, suu - svv)
    return np.column_stack([cu, cv]), np.nan_to_num(roundness), np.column_stack([np.cos(angle), np.sin(angle)])


def _split(weight: np.ndarray, centres: np.ndarray, axis: np.ndarray, iterations: int = 8
           ) -> tuple[np.ndarray, np.ndarray]:
    """Two centroids per merged blob by weighted 2-means along its long axis: ``(2K, 2)`` px (from each patch's
    corner) and their areas ``(2K,)``, the K halves on the positive side of the axis first, then the K others."""
    steps = np.arange(weight.shape[1], dtype=np.float64)
    u, v = steps[None, None, :], steps[None, :, None]
    along = (u - centres[:, 0, None, None]) * axis[:, 0, None, None] + (v - centres[:, 1, None, None]) * axis[:, 1, None, None]
    split = np.zeros(len(weight))
    for _ in range(iterations):
        upper = np.where(along > split[:, None, None], weight, 0.0)
        lower = weight - upper
        with np.errstate(invalid="ignore", divide="ignore"):
            mid = 0.5 * ((upper * along).sum(axis=(1, 2)) / upper.sum(axis=(1, 2))
                         + (lower * along).sum(axis=(1, 2)) / lower.sum(axis=(1, 2)))
        split = np.nan_to_num(mid)
    cents, areas = [], []
    for part in (upper, lower):
        m0 = part.sum(axis=(1, 2))
        with np.errstate(invalid="ignore", divide="ignore"):
            cents.append(np.column_stack([(part * u).sum(axis=(1, 2)) / m0, (part * v).sum(axis=(1, 2)) / m0]))
        areas.append(np.count_nonzero(part, axis=(1, 2)).astype(float))
    return np.concatenate(cents), np.concatenate(areas)


def reflection_mask(frames: list[np.ndarray], *, threshold_dn: int = 40, grow_px: int = 3) -> np.ndarray:
    """A static-reflection mask from a short capture of the empty volume: ``(H, W)`` bool, True where any of the
    ``frames`` (each ``(H, W)`` uint8) is above ``threshold_dn``, grown by ``grow_px`` (QTM's and Motive's masks)."""
    bright = np.zeros(frames[0].shape, np.uint8)
    for f in frames:
        bright |= (f > threshold_dn).astype(np.uint8)
    if grow_px:
        bright = cv2.dilate(bright, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1,) * 2))
    return bright.astype(bool)
