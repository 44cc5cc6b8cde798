"""Wand calibration of a rig: from intrinsics and wand samples to a calibration in the GCS.

1. Start: the chained pairwise extrinsics (:mod:`.extrinsics`), or, to *refine*, an earlier calibration of the
   same cameras. A camera that was bumped since is found there (its median reprojection distance above
   :data:`MOVED_FACTOR` times the rig's and :data:`MOVED_PX`) and placed again by ``cv2.solvePnPRansac`` on the
   wand markers triangulated by the other cameras.
2. Bundle adjustment (:mod:`.bundle`), holding the root camera (from scratch) or the unmoved camera with the most
   samples (refining), optionally refining the intrinsics. Refining, every camera further than :data:`MOVED_MM` or
   :data:`MOVED_DEG` from its earlier pose is reported as moved, with how far.
3. World frame: the L-frame's GCS when one is given (:mod:`.ground`); else, when refining, the earlier
   calibration's (the held camera keeps its pose); else the root camera's frame (axes "unknown").

The wand length figure (mean and SD, mm) is that of the wand's end markers triangulated by the final cameras, frame by
frame, from the observations the adjustment kept: the bundle adjustment's own points are held to the length.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import time
from importlib.metadata import version

import cv2
import numpy as np

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.rig.cameras import Camera

from . import bundle, extrinsics, ground
from .wand import WandSamples

log = logging.getLogger(__name__)

MOVED_FACTOR = 5.0
"""Refining: a camera whose median reprojection distance is this many times the rig's has moved ..."""
MOVED_PX = 2.0
"""... when it is also above this (px)."""
MOVED_MM = 2.0
"""Refining: a camera whose centre is this far from the earlier calibration's (mm) ..."""
MOVED_DEG = 0.05
"""... or that has turned by this much (degrees) is reported as moved."""
PNP_PX = 10.0
"""The RANSAC threshold of placing a moved camera again (px): loose, as the intrinsics may still be refined."""


@dataclasses.dataclass(frozen=True, eq=False)
class WandCalibration:
    """The result: the ``calibration``, the ``adjustment``, the ``samples`` it used (flips resolved), the
    ``grounding`` (or None), the triangulated wand ``lengths_mm`` (F,) (NaN where not seen), ``points_mm``
    (F, M, 3) the wand markers triangulated in the final frame, ``moved`` (refining) the cameras that moved since
    the earlier calibration (:func:`movements`) and
    the time of the start (``init_s``: initialisation or re-placing) and of the bundle adjustment (``bundle_s``)."""

    calibration: Calibration
    adjustment: bundle.Adjustment
    samples: WandSamples
    grounding: ground.Grounding | None
    lengths_mm: np.ndarray
    points_mm: np.ndarray
    moved: dict[str, tuple[float, float]]
    init_s: float
    bundle_s: float


def _moved(cameras: list[Camera], samples: WandSamples) -> list[int]:
    """The cameras whose wand samples disagree with the rest of the rig (see the module docstring)."""
    points, use = bundle.triangulate(cameras, samples, samples.observed)
    error = np.where(use, bundle.reprojection(cameras, samples, points), np.nan)
    rig = np.nanmedian(error)
    per = np.array([np.nanmedian(error[:, c]) if use[:, c].any() else np.nan for c in range(len(cameras))])
    return [c for c in range(len(cameras)) if per[c] > max(MOVED_FACTOR * rig, MOVED_PX)]


def _place(cameras: list[Camera], samples: WandSamples, c: int, others: list[int]) -> Camera:
    """Camera ``c`` placed by PnP on the wand markers triangulated by the cameras ``others``."""
    seen = samples.observed.copy()
    seen[:, [k for k in range(len(cameras)) if k not in others]] = False
    points, _ = bundle.triangulate(cameras, samples, seen)
    ok = np.isfinite(points).all(axis=2) & samples.observed[:, c]
    if ok.sum() < 6:
        raise CalibrationError(
            f"camera {cameras[c].id} has moved, and shares too few wand samples with the other "
            "cameras to be placed again"
        )
    K, dist, rvec, tvec = cameras[c].opencv()
    found, rvec, tvec, _ = cv2.solvePnPRansac(
        points[ok],
        samples.uv[:, c][ok],
        K,
        dist,
        rvec.copy(),
        tvec.copy(),
        useExtrinsicGuess=False,
        reprojectionError=PNP_PX,
    )
    if not found:
        raise CalibrationError(f"camera {cameras[c].id} has moved, and could not be placed again (PnP failed)")
    return Camera.from_opencv(cameras[c].id, cameras[c].resolution, K, dist, rvec, tvec, rms_px=cameras[c].rms_px)


def _start(
    intrinsics: list[Camera], samples: WandSamples, refine_from: Calibration | None
) -> tuple[list[Camera], WandSamples, int]:
    """The starting cameras, the samples with their flips resolved, and the camera to hold."""
    if refine_from is None:
        return extrinsics.initialise(samples, intrinsics)
    try:
        cameras = [dataclasses.replace(refine_from.camera(c.id), K=c.K, dist=c.dist, lens=c.lens) for c in intrinsics]
    except CalibrationError as e:
        raise CalibrationError(f"refine: the earlier calibration lacks a camera of the wand samples: {e}") from e
    if samples.target.ambiguous:
        samples = extrinsics.resolve_flips(samples, extrinsics.normalized(samples, cameras), cameras)
    moved = _moved(cameras, samples)
    still = [c for c in range(len(cameras)) if c not in moved]
    if len(still) < 2:
        raise CalibrationError("refine: most cameras have moved since the earlier calibration: calibrate afresh")
    for c in moved:
        log.warning("camera %s has moved since the earlier calibration: placing it again", cameras[c].id)
        cameras[c] = _place(cameras, samples, c, still)
    counts = samples.seen.sum(axis=0)
    return cameras, samples, max(still, key=lambda c: counts[c])


def calibrate(
    intrinsics: list[Camera],
    samples: WandSamples,
    *,
    lframe: tuple[list, np.ndarray] | None = None,
    refine_from: Calibration | None = None,
    refine_intrinsics: bool = False,
    sources: tuple[str, ...] = (),
) -> WandCalibration:
    """The calibration of the cameras ``intrinsics`` (their K, distortion and resolution; poses ignored) from the
    wand ``samples``; ``lframe``: the L-frame's centroids ``[f][c]`` (n, 2) px and geometry (N, 3) mm GCS;
    ``refine_from``: an earlier calibration to start from (module docstring)."""
    start = time.perf_counter()
    cameras, samples, fixed = _start(intrinsics, samples, refine_from)
    init_s = time.perf_counter() - start
    adjustment = bundle.adjust(cameras, samples, fixed=fixed, intrinsics=refine_intrinsics)
    cameras = adjustment.cameras
    grounding = None
    if lframe is not None:
        grounding = ground.lframe(cameras, lframe[0], lframe[1])
        cameras = grounding.cameras
        gcs = GCS(origin="the L-frame's origin (its geometry's (0, 0, 0)), on the floor", up="+Z", anterior="+Y")
    elif refine_from is not None:
        gcs = refine_from.gcs
    else:
        gcs = GCS(origin=f"the centre of camera {cameras[fixed].id} (no L-frame)", up="unknown", anterior="unknown")
    kept = np.isfinite(adjustment.residuals_px)
    points, _ = bundle.triangulate(cameras, samples, kept)
    lengths = np.linalg.norm(points[:, -1] - points[:, 0], axis=1)
    rms = [
        float(np.sqrt(np.nanmean(adjustment.residuals_px[:, c] ** 2))) if kept[:, c].any() else None
        for c in range(len(cameras))
    ]
    cameras = [dataclasses.replace(c, rms_px=r) for c, r in zip(cameras, rms)]
    moved = {} if refine_from is None else movements(refine_from, cameras)
    method = "wand-refine" if refine_from is not None else "wand"
    notes = (
        f"{type(samples.target).__name__.lower()} {samples.target.length_mm:g} mm ({samples.target.n_markers} "
        f"markers); triangulated length "
        f"{np.nanmean(lengths):.3f} ± {np.nanstd(lengths):.3f} mm; σ {adjustment.sigma_px:.3f} px"
        + ("; intrinsics refined" if refine_intrinsics else "")
        + (f"; moved since the earlier calibration: {', '.join(moved)}" if moved else "")
    )
    for camera_id, (mm, deg) in moved.items():
        log.warning("camera %s has moved by %.1f mm and %.2f° since the earlier calibration", camera_id, mm, deg)
    provenance = Provenance(
        method=method,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        software=f"mocapd {version('mocapd')}",
        sources=sources,
        notes=notes,
    )
    return WandCalibration(
        Calibration(tuple(cameras), gcs, provenance),
        adjustment,
        samples,
        grounding,
        lengths,
        points,
        moved,
        init_s,
        adjustment.seconds,
    )


def movements(earlier: Calibration, cameras: list[Camera]) -> dict[str, tuple[float, float]]:
    """Camera id → (centre distance mm, rotation angle degrees) of each of ``cameras`` that is further than
    :data:`MOVED_MM` or :data:`MOVED_DEG` from its pose in ``earlier``."""
    out = {}
    for c in cameras:
        e = earlier.camera(c.id)
        mm = float(np.linalg.norm(c.center_mm - e.center_mm))
        deg = float(np.degrees(np.arccos(np.clip((np.trace(e.R.T @ c.R) - 1) / 2, -1.0, 1.0))))
        if mm > MOVED_MM or deg > MOVED_DEG:
            out[c.id] = (mm, deg)
    return out
