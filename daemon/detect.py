"""Marker detection: a camera frame → sub-pixel marker centroids. Runs in each camera's own thread; pixels go no
further (DESIGN.md, "Data flow").

The method, chosen for speed (``bench/bench_detect.py``):

1. Candidates on every second row (a strided view, no copy), thresholded into a buffer kept from frame to frame
   and traced with ``cv2.findContoursLinkRuns`` (run-based, about twice as fast as ``cv2.findContours``; it also
   lists the rims of holes, whose boxes lie within their blob's and are dropped), whose bounding rects, grown to the
   rows between, are the blobs' boxes. A blob 2 px tall or more always crosses a sampled row: every marker of 4 px
   or more, and any compact blob of ``min_diameter_px`` (2 px).
2. All boxes are gathered at once, in full resolution, by one fancy index into a strided view of the frame's
   windows, into one ``(N, Sv, Su)`` array, where the pixels above the threshold weigh ``I − threshold`` (pixels
   outside the box, or under a static-reflection mask, weigh 0). The intensity-weighted centroid, the area, the
   equivalent diameter and the roundness (√(λ₂/λ₁) of the weighted second moments) follow from the moments, two
   small matrix products for all blobs.
3. A blob much longer than wide is two markers merged: it is split in two by a weighted 2-means along its long
   axis, and both halves are flagged ``SPLIT``. A blob touching the image edge is flagged ``EDGE`` (its centroid
   is pulled inwards) and never split. Blobs outside the size limits, or not round enough to be one or two markers, are dropped.
4. Centroids are undistorted with the camera's calibration before they leave the camera thread.

Pixel (u, v) has its centre at integer coordinates (OpenCV).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import logging

import cv2
import numpy as np

from . import config
from .calibration.cameras import Camera
from .errors import CalibrationError

log = logging.getLogger(__name__)

_GROW = np.array([[0, 0, 1, 1], [2, 2, 0, 0], [0, 0, 0, 1], [0, 2, 0, 0]])
_GROW_SHIFT = np.array([-1, 0, -1, 1])
"""A contour's rect ``(x, y, w, h)`` on the sampled rows → its blob's box ``(y0, y1, x0, x1)`` px in the frame (ends
exclusive), as ``rect @ _GROW + _GROW_SHIFT``: one pixel more on each side, and the rows from the one before the
first sampled row to the one after the last (a round blob's widest row may be an unsampled one; the next sampled rows
are dark)."""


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
        self._keep_rows = None if mask is None else self._keep[::2] * np.uint8(255)
        self._binary = np.zeros((0, 0), np.uint8)
        """The sampled rows' threshold map, kept from frame to frame (a detector serves one camera's thread)."""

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
        boxes = self._boxes(pixels)
        if not len(boxes):
            empty = np.zeros(0)
            return np.zeros((0, 2)), empty, empty, empty, np.zeros(0, np.uint8)
        weight, corners = _gather(pixels, boxes, s.threshold_dn, self._keep)
        local_centres, area, roundness, angle = _moments(weight)
        centres = local_centres + corners
        diameter = np.sqrt(area * (4 / np.pi))
        edge = (boxes == (0, h, 0, w)).any(axis=1)
        plausible = ((diameter >= s.min_diameter_px) & (diameter <= s.max_diameter_px)
                     & (roundness >= s.min_split_roundness))
        single = plausible & ((roundness >= s.min_roundness) | edge)     # a cut blob is not round, yet one
        merged = plausible & ~single
        flags = edge * np.uint8(Flag.EDGE)
        out = [centres[single], area[single], diameter[single], roundness[single], flags[single]]
        if merged.any():
            halves, areas = _split(weight[merged], local_centres[merged], angle[merged])
            halves += np.tile(corners[merged], (2, 1))
            out = [np.concatenate([a, b]) for a, b in zip(out, (
                halves, areas, np.sqrt(areas * (4 / np.pi)), np.tile(roundness[merged], 2),
                np.tile(flags[merged], 2) | np.uint8(Flag.SPLIT)))]
        return tuple(out)

    def _boxes(self, pixels: np.ndarray) -> np.ndarray:
        """``(N, 4)`` boxes ``(y0, y1, x0, x1)`` px (ends exclusive) of the blobs of the ``(H, W)`` uint8 image,
        found on every second row."""
        h, w = pixels.shape
        if self._binary.shape != ((h + 1) // 2, w):
            self._binary = np.empty(((h + 1) // 2, w), np.uint8)
        binary = cv2.threshold(pixels[::2], self.settings.threshold_dn, 255, cv2.THRESH_BINARY, dst=self._binary)[1]
        if self._keep_rows is not None:
            cv2.bitwise_and(binary, self._keep_rows, dst=binary)
        contours = cv2.findContoursLinkRuns(binary)[0]
        if not contours:
            return np.zeros((0, 4), int)
        boxes = np.array([cv2.boundingRect(c) for c in contours]) @ _GROW + _GROW_SHIFT
        y0, y1, x0, x1 = boxes.T
        # A hole's rim is listed as a contour of its own, inside its blob's box: a blob's box is within no other.
        within = np.count_nonzero((y0[:, None] <= y0) & (y1[:, None] >= y1) & (x0[:, None] <= x0) & (x1[:, None] >= x1),
                                  axis=0) > 1
        np.minimum(np.maximum(boxes, 0, out=boxes), (h, h, w, w), out=boxes)
        big = (boxes[:, 1::2] - boxes[:, ::2]).max(axis=1) > 2 * self.settings.max_diameter_px + 4
        return boxes[~(within | big)]


def _gather(pixels: np.ndarray, boxes: np.ndarray, threshold: int, keep: np.ndarray | None
            ) -> tuple[np.ndarray, np.ndarray]:
    """The ``(N, 4)`` boxes' pixels at once: ``(N, Sv, Su)`` uint8 weights, each pixel's brightness above
    ``threshold`` (0 at or below it, outside its box, and where ``keep``, ``(H, W)`` uint8, is 0: under the
    reflection mask), and the ``(N, 2)`` (u, v) px corners of the patches (a box's own, but for a box near the far
    edges: its patch ends there)."""
    h, w = pixels.shape
    starts, extents = boxes[:, ::2], boxes[:, 1::2] - boxes[:, ::2]           # (N, 2) v, u
    size = extents.max(axis=0)
    origins = np.minimum(starts, (h, w) - size)
    weight = _windows(pixels, *size)[origins[:, 0], origins[:, 1]]            # one gather, in C
    if keep is not None:
        weight *= _windows(keep, *size)[origins[:, 0], origins[:, 1]]
    flat = weight.reshape(len(boxes), -1)
    cv2.subtract(flat, threshold, dst=flat)                                   # saturates at 0
    steps, first = np.arange(size.max()), (starts - origins)[:, :, None]
    inside = ((steps >= first) & (steps < first + extents[:, :, None])).view(np.uint8)      # (N, 2, S): v, u
    weight *= np.einsum("nv,nu->nvu", inside[:, 0, :size[0]], inside[:, 1, :size[1]])
    return weight, origins[:, ::-1]


def _windows(image: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """``(H − rows + 1, W − cols + 1, rows, cols)`` read-only view: the window of that size at each pixel of
    ``image``, as its top-left corner."""
    h, w = image.shape
    return np.lib.stride_tricks.as_strided(image, (h - rows + 1, w - cols + 1, rows, cols), image.strides * 2,
                                           writeable=False)


@functools.lru_cache(maxsize=8)
def _powers(size: int) -> np.ndarray:
    """``(3, S)`` float64: 1, k, k² for the pixel offsets k of a patch, for its moments."""
    return np.arange(size, dtype=np.float64) ** np.arange(3)[:, None]


def _moments(weight: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weighted centroids ``(N, 2)`` (u, v from each patch's corner), areas ``(N,)`` (pixels of non-zero weight),
    roundness ``(N,)`` (√(λ₂/λ₁) of the weighted second moments, 0 for a single pixel) and the long axes' angles
    ``(N,)`` (rad, from u towards v) of ``(N, Sv, Su)`` uint8 weights."""
    n, rows, cols = weight.shape
    m = _powers(rows) @ weight.astype(np.float64) @ _powers(cols).T                        # (N, 3, 3): Σ vᵖ u^q w
    m /= m[:, :1, :1]
    cu, cv = m[:, 0, 1], m[:, 1, 0]
    suu, svv, suv = m[:, 0, 2] - cu * cu, m[:, 2, 0] - cv * cv, m[:, 1, 1] - cu * cv
    mean, half_gap = (suu + svv) / 2, np.hypot((suu - svv) / 2, suv)                        # λ = mean ± half_gap
    roundness = np.sqrt(np.divide(np.maximum(mean - half_gap, 0), mean + half_gap,
                                  out=np.zeros(n), where=mean > 0))
    area = np.sign(weight.reshape(n, -1)).sum(axis=1, dtype=np.int32).astype(np.float64)
    return np.column_stack([cu, cv]), area, roundness, 0.5 * np.arctan2(2 * suv, suu - svv)


def _split(weight: np.ndarray, centres: np.ndarray, angle: np.ndarray, iterations: int = 8
           ) -> tuple[np.ndarray, np.ndarray]:
    """Two centroids per merged blob by weighted 2-means along its long axis (at ``angle`` ``(K,)`` rad): ``(2K, 2)``
    px (from each patch's corner) and their areas ``(2K,)``, the K halves on the positive side of the axis first,
    then the K others."""
    axis = np.column_stack([np.cos(angle), np.sin(angle)])
    v, u = np.arange(weight.shape[1], dtype=np.float64)[:, None], np.arange(weight.shape[2], dtype=np.float64)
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
