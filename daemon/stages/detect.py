"""Marker detection: a camera frame → sub-pixel marker centroids. Runs in each camera's own thread; pixels go no
further (DESIGN.md, "Data flow").

Detection is one call in C (``_blobscan.detect``) that lets the interpreter lock go once, for the whole frame, and
returns the final centroids, so that camera threads detecting at once do not hand the lock to each other between
small steps (what it costs, and what it replaced: docs/daemon.md; ``bench/bench_detect.py``):

1. One pass over the ``(H, W)`` uint8 frame (``_blobscan.c``), reading each pixel once: dark stretches are skipped 64
   bytes at a time (their bytewise maximum in four SSE2 registers; without SSE2, 8 words at a time), the runs of
   pixels above ``threshold_dn`` (and outside the static-reflection mask) on each row are joined to those they touch
   on the row above, diagonals included (8-connectivity), by union-find, so that a blob whose branches meet only
   lower down (a U, a ring around a dark hole) is one. Each blob accumulates its weighted moments
   (w = I − threshold) exactly, in integers about a local origin, with its pixel count and bounding box: its
   intensity-weighted centroid (px), its area (px), its weighted central second moments (px²), its box and whether
   it touches the image border (``_blobscan.scan`` gives these records alone).
2. Each blob's equivalent diameter √(4·area/π), its roundness √(λ₂/λ₁) of the second moments (0 for a single
   pixel), and the filters: blobs outside the size limits, or not round enough to be one or two markers
   (``min_split_roundness``), are dropped.
3. A blob much longer than wide (below ``min_roundness``) is two markers merged: its box is read again, its pixels
   projected on the long axis and cut at the exact weighted 2-means of those positions (the pixels sorted along the
   axis, every cut scored, no iterations; ``_blobscan.split`` does this alone); both halves are flagged ``SPLIT``
   and keep the blob's roundness. A blob touching the image border is flagged ``EDGE`` (its centroid is pulled
   inwards) and never split.
4. The result, one buffer (the markers in the order their first pixel is met, then the merged blobs' halves on the
   positive side of the axis, then their other halves), is wrapped as numpy arrays without a copy
   (:func:`centroid_views`), and the centroids are undistorted with the camera's calibration before they leave
   the camera thread.

Pixel (u, v) has its centre at integer coordinates (OpenCV).
"""

from __future__ import annotations

import dataclasses
import enum
import logging
from pathlib import Path

import cv2
import numpy as np

from mocapd.daemon.core.config import CameraDetectConfig, DetectConfig, DetectorConfig
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig.cameras import Camera

from . import _blobscan

log = logging.getLogger(__name__)

_CENTROID_FLOATS = 5
"""float64 per centroid in :func:`_blobscan.detect`'s result (u, v, area, diameter, roundness), then one uint8
(flags)."""

MASK_WHITE = 128
"""A mask file's pixels this bright or brighter are ignored (:func:`read_mask`)."""


class Flag(enum.IntFlag):
    """Per-centroid flags."""

    EDGE = 1
    """The blob touches the image border: it may be cut, and its centroid biased inwards."""
    SPLIT = 2
    """One of two centroids split from a merged blob: less accurate than an isolated marker."""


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
    ``(H, W)`` bool array, True where static reflections are to be ignored (see :func:`reflection_mask`, and
    :func:`read_mask` for a mask file). :meth:`configured` makes a camera's detector as the daemon's config sets it.
    A detector keeps nothing from frame to frame: threads may share one."""

    def __init__(
        self,
        settings: DetectorConfig = DetectorConfig(),
        *,
        camera: Camera | None = None,
        mask: np.ndarray | None = None,
    ):
        self.settings = settings
        self.camera = camera
        self.mask = None if mask is None else np.ascontiguousarray(mask, dtype=bool)
        self._keep = None if mask is None else (~self.mask).view(np.uint8)

    @classmethod
    def configured(cls, detect: DetectConfig, camera: Camera) -> Detector:
        """The detector of ``camera`` (its calibration) as ``[detect]`` sets it: :meth:`of_camera` with the
        calibration's id and resolution, undistorting with it."""
        return cls.of_camera(detect, camera.id, camera.resolution, camera=camera)

    @classmethod
    def of_camera(
        cls, detect: DetectConfig, camera_id: str, resolution: tuple[int, int], *, camera: Camera | None = None
    ) -> Detector:
        """The detector of camera ``camera_id`` of ``resolution`` ``(W, H)`` px as ``[detect]`` sets it: the settings
        there, but those ``[detect.cameras.<camera id>]`` sets, and the mask file named there; undistorting with
        ``camera`` (its calibration) when given (a camera node's detector has none: the central daemon undistorts).
        ConfigError for a mask file that cannot be read or is not of that resolution."""
        own = detect.cameras.get(camera_id, CameraDetectConfig())
        settings = DetectorConfig(
            **{
                f.name: getattr(detect, f.name) if getattr(own, f.name) is None else getattr(own, f.name)
                for f in dataclasses.fields(DetectorConfig)
            }
        )
        mask = None if own.mask is None else read_mask(own.mask, resolution, key=f"detect.cameras.{camera_id}.mask")
        return cls(settings, camera=camera, mask=mask)

    def process(self, frame) -> Centroids:
        """Centroids of ``frame`` (a :class:`mocapd.drivers.camera.Frame`): those found in its pixels, or the ones
        its camera found itself (``frame.blobs``), which no setting or mask of this detector changes."""
        raw, area, diameter, roundness, flags = self.blobs(frame.pixels) if frame.blobs is None else frame.blobs
        uv = self.camera.undistort(raw) if self.camera is not None else raw
        return Centroids(
            frame.camera_id,
            frame.frame_id,
            frame.trigger_index,
            frame.t_device_ns,
            frame.t_host_ns,
            uv,
            raw,
            area,
            diameter,
            roundness,
            flags,
        )

    def blobs(self, pixels: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(raw_px (N, 2), area (N,), diameter (N,), roundness (N,), flags (N,))`` of the ``(H, W)`` uint8 image
        (any strides), as :func:`centroid_views` gives them."""
        return centroid_views(self.detect(pixels))

    def detect(self, pixels: np.ndarray) -> bytes:
        """The centroids of the ``(H, W)`` uint8 image (any strides) in :func:`_blobscan.detect`'s layout: one call in
        C, without the interpreter lock."""
        if self.mask is not None and self.mask.shape != pixels.shape:
            raise CalibrationError(f"detector: the mask is {self.mask.shape[::-1]} px, the frame {pixels.shape[::-1]}")
        s = self.settings
        return _blobscan.detect(
            pixels,
            s.threshold_dn,
            s.min_diameter_px,
            s.max_diameter_px,
            s.min_roundness,
            s.min_split_roundness,
            self._keep,
        )


def centroid_views(found: bytes) -> tuple[np.ndarray, ...]:
    """The N centroids of :func:`_blobscan.detect`'s result ``found`` as read-only views of it: ``raw_px`` (N, 2)
    float64 observed centroids (px), ``area`` (N,) float64 pixels above the threshold, ``diameter`` (N,) float64 of
    a disk of that area (px), ``roundness`` (N,) float64 √(λ₂/λ₁) in [0, 1] and ``flags`` (N,) uint8 :class:`Flag`
    bits; the markers in the order their first pixel is met (row by row), then the positive-side halves of the merged
    blobs, then their other halves (NaN, NaN, 0 px where a blob had nothing to cut)."""
    n = len(found) // (_CENTROID_FLOATS * 8 + 1)
    fields = np.frombuffer(found, np.float64, _CENTROID_FLOATS * n)
    return (
        fields[: 2 * n].reshape(n, 2),
        fields[2 * n : 3 * n],
        fields[3 * n : 4 * n],
        fields[4 * n :],
        np.frombuffer(found, np.uint8, n, fields.nbytes),
    )


def read_mask(path: str, resolution: tuple[int, int], *, key: str) -> np.ndarray:
    """The mask in the image file at ``path`` (PNG, grey or colour, read as 8-bit grey), ``(H, W)`` bool, True where
    it is white (:data:`MASK_WHITE` or brighter), for a camera of ``resolution`` ``(W, H)`` px. ConfigError naming the
    config ``key`` and the file when it cannot be read, is not an image or has another size."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"{key}: cannot read {path}: {e.strerror}") from e
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ConfigError(f"{key}: {path} is not an image (expected a PNG file, white where to ignore)")
    if image.shape[::-1] != tuple(resolution):
        raise ConfigError(
            f"{key}: {path} is {image.shape[1]}×{image.shape[0]} px, expected the camera's "
            f"{resolution[0]}×{resolution[1]}"
        )
    return image >= MASK_WHITE


def reflection_mask(frames: list[np.ndarray], *, threshold_dn: int = 40, grow_px: int = 3) -> np.ndarray:
    """A static-reflection mask from a short capture of the empty volume: ``(H, W)`` bool, True where any of the
    ``frames`` (each ``(H, W)`` uint8) is above ``threshold_dn``, grown by ``grow_px`` (QTM's and Motive's masks)."""
    bright = np.zeros(frames[0].shape, np.uint8)
    for f in frames:
        bright |= (f > threshold_dn).astype(np.uint8)
    if grow_px:
        bright = cv2.dilate(bright, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow_px + 1,) * 2))
    return bright.astype(bool)
