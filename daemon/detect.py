"""Marker detection: a camera frame → sub-pixel marker centroids. Runs in each camera's own thread; pixels go no
further (DESIGN.md, "Data flow").

The method, chosen for speed (``bench/bench_detect.py``):

1. One pass in C over the ``(H, W)`` uint8 frame (``_blobscan.c``), reading each pixel once: dark stretches are
   skipped 64 bytes at a time (word arithmetic, 8 bytes at once), the runs of pixels above ``threshold_dn`` (and
   outside the static-reflection mask) on each row are joined to those they touch on the row above, diagonals
   included (8-connectivity), by union-find, so that a blob whose branches meet only lower down (a U, a ring around
   a dark hole) is one. Each blob accumulates its weighted moments (w = I − threshold) exactly, in integers about a
   local origin, with its pixel count and bounding box. It comes back as one ``(N, 11)`` float64 record per blob:
   the intensity-weighted centroid (px), the area (px), the weighted central second moments (px²), the box and
   whether it touches the image border. Why C: OpenCV's and numpy's stages were each fast, but putting them together
   took some 80 small calls, most of the time (6× a copy of the frame), and each handed the interpreter lock over,
   so camera threads detecting at once slowed each other down. The pass costs about a copy, and lets the lock go
   for its whole length: the cameras' threads detect at the same time.
2. A few numpy calls over the records: the equivalent diameter, the roundness √(λ₂/λ₁) of the second moments, and
   the filters.
3. A blob much longer than wide is two markers merged (in the simulator's walk, 55 % of the camera frames have one):
   it is split in two by a second function in C (``_blobscan.split``, also without the lock) that reads only these
   blobs' boxes, projects their pixels on the long axis and cuts them at the exact weighted 2-means of those
   positions (the pixels sorted along the axis, every cut scored, no iterations); both halves are flagged ``SPLIT``.
   A blob touching the image border is flagged ``EDGE`` (its centroid is pulled inwards) and never split. Blobs
   outside the size limits, or not round enough to be one or two markers, are dropped.
4. Centroids are undistorted with the camera's calibration before they leave the camera thread.

Pixel (u, v) has its centre at integer coordinates (OpenCV).
"""

from __future__ import annotations

import dataclasses
import enum
import logging

import cv2
import numpy as np

from . import _blobscan, config
from .calibration.cameras import Camera
from .errors import CalibrationError

log = logging.getLogger(__name__)

class Flag(enum.IntFlag):
    """Per-centroid flags."""
    EDGE = 1
    """The blob touches the image border: it may be cut, and its centroid biased inwards."""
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
    ``(H, W)`` bool array, True where static reflections are to be ignored (see :func:`reflection_mask`). A detector
    keeps nothing from frame to frame: threads may share one."""

    def __init__(self, settings: DetectorConfig = DetectorConfig(), *, camera: Camera | None = None,
                 mask: np.ndarray | None = None):
        self.settings = settings
        self.camera = camera
        self.mask = None if mask is None else np.ascontiguousarray(mask, dtype=bool)
        self._keep = None if mask is None else (~self.mask).view(np.uint8)

    def process(self, frame) -> Centroids:
        """Centroids of ``frame`` (a :class:`mocapd.drivers.camera.Frame`)."""
        raw, area, diameter, roundness, flags = self.blobs(frame.pixels)
        uv = self.camera.undistort(raw) if self.camera is not None else raw
        return Centroids(frame.camera_id, frame.frame_id, frame.trigger_index, frame.t_device_ns, frame.t_host_ns,
                         uv, raw, area, diameter, roundness, flags)

    def blobs(self, pixels: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(raw_px (N, 2), area (N,), diameter (N,), roundness (N,), flags (N,))`` of the ``(H, W)`` uint8 image
        (any strides)."""
        if self.mask is not None and self.mask.shape != pixels.shape:
            raise CalibrationError(f"detector: the mask is {self.mask.shape[::-1]} px, the frame {pixels.shape[::-1]}")
        return self.measure(pixels, self.scan(pixels))

    def scan(self, pixels: np.ndarray) -> np.ndarray:
        """The ``(N, 11)`` float64 records of the blobs of the ``(H, W)`` uint8 image, in one pass: centroid u, v
        (px), area (px), weighted central moments uu, vv, uv (px²), box x0, y0, x1, y1 (px, ends exclusive), and 1
        where the blob touches the border (else 0)."""
        return np.frombuffer(_blobscan.scan(pixels, self.settings.threshold_dn, self._keep),
                             np.float64).reshape(-1, 11)

    def measure(self, pixels: np.ndarray, records: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`blobs` from the ``records`` of :meth:`scan`: the filters, and the split of merged blobs (their
        boxes read again from ``pixels``: the positive side's halves first, then the others)."""
        s = self.settings
        centres, area = records[:, :2], records[:, 2]
        suu, svv, suv = records[:, 3], records[:, 4], records[:, 5]
        mean, half_gap = (suu + svv) / 2, np.hypot((suu - svv) / 2, suv)                    # λ = mean ± half_gap
        roundness = np.sqrt(np.divide(np.maximum(mean - half_gap, 0), mean + half_gap,
                                      out=np.zeros(len(records)), where=mean > 0))     # 0 for a single pixel
        diameter = np.sqrt(area * (4 / np.pi))
        edge = records[:, 10] != 0
        plausible = ((diameter >= s.min_diameter_px) & (diameter <= s.max_diameter_px)
                     & (roundness >= s.min_split_roundness))
        single = plausible & ((roundness >= s.min_roundness) | edge)     # a cut blob is not round, yet one
        merged = plausible & ~single
        flags = edge * np.uint8(Flag.EDGE)
        out = [centres[single], area[single], diameter[single], roundness[single], flags[single]]
        if merged.any():
            angle = 0.5 * np.arctan2(2 * suv[merged], suu[merged] - svv[merged])              # the long axis
            halves = np.frombuffer(_blobscan.split(pixels, s.threshold_dn, records[merged, 6:10], centres[merged],
                                                   angle, self._keep), np.float64).reshape(-1, 3)
            areas = halves[:, 2]
            out = [np.concatenate([a, b]) for a, b in zip(out, (
                halves[:, :2], areas, np.sqrt(areas * (4 / np.pi)), np.tile(roundness[merged], 2),
                np.tile(flags[merged], 2) | np.uint8(Flag.SPLIT)))]
        return tuple(out)


def reflection_mask(frames: list[np.ndarray], *, threshold_dn: int = 40, grow_px: int = 3) -> np.ndarray:
    """A static-reflection mask from a short capture of the empty volume: ``(H, W)`` bool, True where any of the
    ``frames`` (each ``(H, W)`` uint8) is above ``threshold_dn``, grown by ``grow_px`` (QTM's and Motive's masks)."""
    bright = np.zeros(frames[0].shape, np.uint8)
    for f in frames:
        bright |= (f > threshold_dn).astype(np.uint8)
    if grow_px:
        bright = cv2.dilate(bright, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1,) * 2))
    return bright.astype(bool)
