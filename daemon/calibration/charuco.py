"""Camera intrinsics from views of a ChArUco board (OpenCV 5), with feedback on the parts of the image still lacking.

Each view (a grey or colour image) goes through ``cv2.aruco.CharucoDetector(board).detectBoard``; its corners, with
their ids, are matched to the board's 3-D corner positions by ``board.matchImagePoints`` (mm, on the board's plane).
A view with fewer than :data:`MIN_CORNERS` corners, or with its corners on one line (``checkCharucoCornersCollinear``)
is left out. The intrinsics are ``cv2.calibrateCamera`` over the views kept: K (with fx, fy, cx, cy) and OpenCV's
five distortion coefficients k1, k2, p1, p2, k3; its RMS reprojection error (px) is the camera's ``rms_px``.

Coverage: the image is split into a :data:`COVERAGE_GRID` grid; a cell is covered when a detected corner fell in it.
:func:`coverage_feedback` names the regions (a 3 × 3 reading: "top left", "centre", ...) of which half the cells or
more are still uncovered, so that the next views can be aimed there: the distortion is known only where corners were
seen (beyond them k3 extrapolates freely).
"""

from __future__ import annotations

import dataclasses
import logging

import cv2
import numpy as np

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.cameras import Camera

log = logging.getLogger(__name__)

MIN_CORNERS = 6
"""A view needs this many detected corners (not on one line) to be used."""
MIN_VIEWS = 4
"""The calibration needs this many usable views."""
COVERAGE_GRID = (12, 9)
"""Columns and rows of the coverage grid over the image."""
_REGIONS = (("top left", "top", "top right"), ("left", "centre", "right"), ("bottom left", "bottom", "bottom right"))


@dataclasses.dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares`` (columns, rows), the square and marker sides in mm, the ArUco dictionary's name
    in ``cv2.aruco`` (``DICT_4X4_50``, ...), and whether it has OpenCV's legacy pattern (boards made before 4.6
    with an even number of rows)."""

    squares: tuple[int, int]
    square_mm: float
    marker_mm: float
    dictionary: str = "DICT_4X4_50"
    legacy: bool = False

    def board(self) -> cv2.aruco.CharucoBoard:
        name = getattr(cv2.aruco, self.dictionary, None)
        if not self.dictionary.startswith("DICT_") or not isinstance(name, int):
            raise CalibrationError(
                f"ChArUco board: unknown ArUco dictionary {self.dictionary!r} (expected a cv2.aruco "
                "name such as DICT_4X4_50)"
            )
        if not 0 < self.marker_mm < self.square_mm or min(self.squares) < 2:
            raise CalibrationError(
                f"ChArUco board: expected 2 or more squares each way and 0 < marker < square, got "
                f"{self.squares} squares of {self.square_mm} mm, markers {self.marker_mm} mm"
            )
        board = cv2.aruco.CharucoBoard(
            self.squares, self.square_mm, self.marker_mm, cv2.aruco.getPredefinedDictionary(name)
        )
        board.setLegacyPattern(self.legacy)
        return board


@dataclasses.dataclass(frozen=True, eq=False)
class View:
    """The corners detected in one image: ``ids`` (n,), ``image_px`` (n, 2), ``board_mm`` (n, 3)."""

    ids: np.ndarray
    image_px: np.ndarray
    board_mm: np.ndarray


def detect(image: np.ndarray, board: cv2.aruco.CharucoBoard) -> View | None:
    """The board's corners in ``image`` (h, w) or (h, w, 3) uint8, or None when too few are usable."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS or board.checkCharucoCornersCollinear(ids):
        return None
    board_mm, image_px = board.matchImagePoints(corners, ids)
    return View(ids.ravel(), image_px.reshape(-1, 2).astype(float), board_mm.reshape(-1, 3).astype(float))


def coverage(views: list[View], resolution: tuple[int, int]) -> np.ndarray:
    """(rows, columns) counts of the corners of ``views`` in each cell of the :data:`COVERAGE_GRID`."""
    w, h = resolution
    columns, rows = COVERAGE_GRID
    uv = np.concatenate([v.image_px for v in views]) if views else np.zeros((0, 2))
    counts, _, _ = np.histogram2d(uv[:, 1], uv[:, 0], bins=(rows, columns), range=((-0.5, h - 0.5), (-0.5, w - 0.5)))
    return counts


def coverage_feedback(counts: np.ndarray) -> str:
    """Which regions of the image still lack corners, from :func:`coverage`'s ``counts``."""
    rows, columns = counts.shape
    r = np.arange(rows) * 3 // rows
    c = np.arange(columns) * 3 // columns
    empty = counts == 0
    lacking = [_REGIONS[i][j] for i in range(3) for j in range(3) if empty[np.ix_(r == i, c == j)].mean() > 0.5]
    covered = 100 * (1 - empty.mean())
    if not lacking:
        return f"corners cover {covered:.0f} % of the image: every region has views"
    return f"corners cover {covered:.0f} % of the image; still lacking: {', '.join(lacking)}"


def calibrate(camera_id: str, resolution: tuple[int, int], views: list[View | None]) -> Camera:
    """The intrinsics of one camera from its ``views`` (None for images without a usable board): a Camera with
    R = I and t = 0 (no pose), OpenCV's five distortion coefficients and ``rms_px``. CalibrationError with too few
    views."""
    used = [v for v in views if v is not None]
    if len(used) < MIN_VIEWS:
        raise CalibrationError(
            f"camera {camera_id}: the ChArUco board was found in {len(used)} of {len(views)} "
            f"images; at least {MIN_VIEWS} are needed (with {MIN_CORNERS} or more corners each)"
        )
    rms, K, dist, _, _ = cv2.calibrateCamera(
        [v.board_mm.astype(np.float32) for v in used],
        [v.image_px.astype(np.float32) for v in used],
        tuple(resolution),
        None,
        None,
    )
    log.info(
        "camera %s: %d views, RMS %.3f px; %s", camera_id, len(used), rms, coverage_feedback(coverage(used, resolution))
    )
    return Camera(camera_id, tuple(resolution), K, np.eye(3), np.zeros(3), dist=dist.ravel()[:5], rms_px=float(rms))
