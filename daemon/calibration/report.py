"""The report of a wand calibration: the figures a person checks, warnings naming cameras, and pictures.

Per camera: the RMS reprojection distance (px) of the observations kept, the number of wand samples (frames in
which it saw the wand, kept), and its image coverage: the fraction of the cells of a :data:`COVERAGE_GRID` grid over
the image in which it saw a wand marker. For the rig: the wand length's mean and SD (mm) over the frames, the noise
estimate and the times. A warning names a camera with fewer than :data:`MIN_SAMPLES` samples, an RMS above
``warn_px`` or :data:`RELATIVE_WARNING` times the median of the cameras', a coverage below :data:`MIN_COVERAGE`,
or, refining, that has moved since the earlier calibration.

Pictures (PNG, drawn with OpenCV): ``rig-top.png`` (the X–Y plane from above) and ``rig-side.png`` (X–Z), with the
cameras (centre, viewing direction, id), the bounding box of the wand samples and the samples themselves, and
``coverage.png``, one heat map per camera of where in its image it saw the wand.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import cv2
import numpy as np

from mocapd.daemon.core.errors import ConfigError

from .wandcal import WandCalibration

log = logging.getLogger(__name__)

RELATIVE_WARNING = 2.0
"""A camera whose RMS is this many times the median of the cameras' is flagged (with three or more cameras)."""
COVERAGE_GRID = (8, 6)
"""Columns and rows of the coverage grid over each image."""
MIN_SAMPLES = 200
"""A camera with fewer wand samples than this is flagged."""
MIN_COVERAGE = 0.5
"""A camera that saw the wand in less than this fraction of its image cells is flagged."""
VIEW_PX = 900
"""The longer side of the rig pictures, px."""
TILE_PX = 320
"""The width of each camera's coverage heat map, px."""


@dataclasses.dataclass(frozen=True)
class CameraReport:
    id: str
    rms_px: float
    samples: int
    coverage: float


@dataclasses.dataclass(frozen=True)
class Report:
    cameras: tuple[CameraReport, ...]
    wand_mean_mm: float
    wand_sd_mm: float
    wand_frames: int
    wand_length_mm: float
    sigma_px: float
    outliers: int
    init_s: float
    bundle_s: float
    lframe_rms_mm: float | None
    warnings: tuple[str, ...]


def _histograms(result: WandCalibration) -> np.ndarray:
    """(C, rows, columns) counts of the kept observations in each cell of each camera's image."""
    kept = np.isfinite(result.adjustment.residuals_px)
    columns, rows = COVERAGE_GRID
    out = np.zeros((len(result.calibration.cameras), rows, columns))
    for c, camera in enumerate(result.calibration.cameras):
        uv = result.samples.uv[:, c][kept[:, c]]
        w, h = camera.resolution
        out[c], _, _ = np.histogram2d(
            uv[:, 1], uv[:, 0], bins=(rows, columns), range=((-0.5, h - 0.5), (-0.5, w - 0.5))
        )
    return out


def build(result: WandCalibration, *, warn_px: float = 1.0) -> Report:
    """The report of ``result``; ``warn_px`` the RMS above which a camera is flagged."""
    kept = np.isfinite(result.adjustment.residuals_px)
    coverage = (_histograms(result) > 0).mean(axis=(1, 2))
    cameras = tuple(
        CameraReport(
            c.id,
            float(c.rms_px) if c.rms_px is not None else float("nan"),
            int(kept[:, i].any(axis=1).sum()),
            float(coverage[i]),
        )
        for i, c in enumerate(result.calibration.cameras)
    )
    median = float(np.nanmedian([c.rms_px for c in cameras]))
    warnings = []
    for c in cameras:
        if c.samples < MIN_SAMPLES:
            warnings.append(
                f"camera {c.id}: only {c.samples} wand samples (fewer than {MIN_SAMPLES}): wave the wand "
                "where it sees it"
            )
        if not c.rms_px <= warn_px:
            warnings.append(f"camera {c.id}: RMS {c.rms_px:.2f} px is above {warn_px:g} px")
        elif len(cameras) >= 3 and c.rms_px > RELATIVE_WARNING * median:
            warnings.append(
                f"camera {c.id}: RMS {c.rms_px:.2f} px is {c.rms_px / median:.1f} times the median of "
                f"the cameras ({median:.2f} px)"
            )
        if c.coverage < MIN_COVERAGE:
            warnings.append(
                f"camera {c.id}: the wand covered only {100 * c.coverage:.0f} % of its image: wave it "
                "near the edges of its view too"
            )
    warnings += [
        f"camera {m}: it has moved by {mm:.1f} mm and {deg:.2f}° since the earlier calibration"
        for m, (mm, deg) in result.moved.items()
    ]
    lengths = result.lengths_mm[np.isfinite(result.lengths_mm)]
    grounding = result.grounding
    return Report(
        cameras,
        float(np.mean(lengths)),
        float(np.std(lengths)),
        len(lengths),
        result.samples.target.length_mm,
        result.adjustment.sigma_px,
        int(result.adjustment.outliers.sum()),
        result.init_s,
        result.bundle_s,
        None if grounding is None else grounding.residual_mm,
        tuple(warnings),
    )


def summary(report: Report) -> str:
    """The report as text: a table of the cameras, the wand figures, the warnings."""
    lines = [f"{'camera':12s} {'samples':>7s} {'rms px':>8s} {'coverage':>8s}"]
    lines += [f"{c.id:12s} {c.samples:7d} {c.rms_px:8.3f} {100 * c.coverage:7.0f}%" for c in report.cameras]
    lines.append(
        f"wand length {report.wand_mean_mm:.3f} ± {report.wand_sd_mm:.3f} mm (SD) over {report.wand_frames} "
        f"frames, nominal {report.wand_length_mm:g} mm; noise σ {report.sigma_px:.3f} px; "
        f"{report.outliers} observations dropped as outliers"
    )
    if report.lframe_rms_mm is not None:
        lines.append(f"L-frame fitted with an RMS of {report.lframe_rms_mm:.2f} mm")
    lines.append(f"time: initialisation {report.init_s:.1f} s, bundle adjustment {report.bundle_s:.1f} s")
    lines += [f"warning: {w}" for w in report.warnings]
    return "\n".join(lines)


def _view(result: WandCalibration, axes: tuple[int, int], title: str) -> np.ndarray:
    """A picture of the rig projected on the world axes ``axes`` (0 X, 1 Y, 2 Z)."""
    centres = np.array([c.center_mm for c in result.calibration.cameras])[:, axes]
    looks = np.array([c.R[2] for c in result.calibration.cameras])[:, axes]
    points = result.points_mm.reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)][:, axes]
    box_lo, box_hi = np.percentile(points, (1, 99), axis=0) if len(points) else (centres.min(0), centres.max(0))
    everything = np.vstack([centres, box_lo, box_hi])
    lo, hi = everything.min(0), everything.max(0)
    span = max(hi - lo) * 1.15 + 1e-9
    mid = (lo + hi) / 2
    size = np.ceil(VIEW_PX * (hi - lo + 0.15 * max(hi - lo)) / span).astype(int) + 60
    image = np.full((size[1], size[0], 3), 255, np.uint8)
    scale = VIEW_PX / span

    def px(p: np.ndarray) -> np.ndarray:
        return np.round(
            np.column_stack([size[0] / 2 + (p[:, 0] - mid[0]) * scale, size[1] / 2 - (p[:, 1] - mid[1]) * scale])
        ).astype(np.int32)

    for u, v in px(points[:: max(1, len(points) // 4000)]):
        cv2.circle(image, (int(u), int(v)), 1, (200, 160, 120), -1)
    a, b = px(np.array([box_lo, box_hi]))
    cv2.rectangle(image, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (60, 60, 60), 1)
    tips = px(centres + looks * 0.08 * span)
    for (u, v), (tu, tv), camera in zip(px(centres), tips, result.calibration.cameras):
        cv2.arrowedLine(image, (int(u), int(v)), (int(tu), int(tv)), (0, 0, 200), 2, tipLength=0.25)
        cv2.circle(image, (int(u), int(v)), 6, (0, 0, 0), -1)
        cv2.putText(
            image, camera.id, (int(u) + 8, int(v) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA
        )
    names = "XYZ"
    cv2.putText(
        image,
        f"{title}: {names[axes[0]]} right, {names[axes[1]]} up (mm); box: 1-99 % of the wand samples",
        (10, 20),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.5,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return image


def _coverage(result: WandCalibration, report: Report) -> np.ndarray:
    """One heat map per camera (log of the samples per cell; grey: none), in rows of four."""
    tiles = []
    for counts, camera, line in zip(_histograms(result), result.calibration.cameras, report.cameras):
        w, h = camera.resolution
        heat = np.log1p(counts) / max(np.log1p(counts).max(), 1e-9)
        cells = cv2.applyColorMap((255 * heat).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        cells[counts == 0] = (60, 60, 60)
        tile = cv2.resize(cells, (TILE_PX, int(round(TILE_PX * h / w))), interpolation=cv2.INTER_NEAREST)
        cv2.putText(
            tile,
            f"{camera.id}: {line.samples} samples, {100 * line.coverage:.0f} %",
            (6, 18),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
        tiles.append(cv2.copyMakeBorder(tile, 4, 4, 4, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255)))
    height = max(t.shape[0] for t in tiles)
    tiles = [
        cv2.copyMakeBorder(t, 0, height - t.shape[0], 0, 0, cv2.BORDER_CONSTANT, value=(255, 255, 255)) for t in tiles
    ]
    tiles += [np.full_like(tiles[0], 255)] * (-len(tiles) % 4)
    return np.vstack([np.hstack(tiles[i : i + 4]) for i in range(0, len(tiles), 4)])


def write(result: WandCalibration, folder: str | Path, report: Report) -> list[Path]:
    """Write ``report.txt``, ``rig-top.png``, ``rig-side.png`` and ``coverage.png`` into ``folder`` (made if
    needed); the paths written."""
    folder = Path(folder)
    images = {
        "rig-top.png": _view(result, (0, 1), "from above"),
        "rig-side.png": _view(result, (0, 2), "from the side"),
        "coverage.png": _coverage(result, report),
    }
    try:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "report.txt").write_text(summary(report) + "\n", encoding="utf-8")
        for name, image in images.items():
            if not cv2.imwrite(str(folder / name), image):
                raise OSError(f"OpenCV could not write {folder / name}")
    except OSError as e:
        raise ConfigError(f"{folder}: cannot write the calibration report: {e}") from e
    return [folder / "report.txt"] + [folder / name for name in images]
