"""``mocapd calibrate``: make a calibration file from control points, or import one made by another tool.

``mocapd calibrate dlt --control POINTS.csv --image CAM=IMAGEPOINTS.csv ... --resolution [CAM=]WxH ...
[--method normalized|classic] [--lens 12|14|16] [--warn-px PX] --out calibration.toml``

``mocapd calibrate import {dlt,qtm,caliscope} FILE ... --out calibration.toml [--resolution [CAM=]WxH ...]
[--unit mm|cm|m] [--id CAM ...]``

Control points are CSV ``id,x,y,z`` (mm), image points CSV ``id,u,v`` (px, v down); a point missing from a camera's
file, or with empty u, v, is unseen by that camera.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import re
from importlib.metadata import version

import numpy as np

from mocapd.daemon.calibration import importers
from mocapd.daemon.calibration.report import RELATIVE_WARNING
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile, dlt
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.rig.cameras import Camera
from mocapd.daemon.stages.reconstruct.triangulate import Triangulator

from .inputs import positive, read_points

log = logging.getLogger(__name__)


def _assignment(text: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected CAM=VALUE, got {text!r}")
    return name, value


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m or not int(m.group(1)) or not int(m.group(2)):
        raise argparse.ArgumentTypeError(f"expected a resolution WxH in px (like 1920x1080), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _resolution(specs: list[str], where: str) -> dict[str, tuple[int, int]] | tuple[int, int]:
    """``--resolution`` values: one ``WxH`` for every camera, or ``CAM=WxH`` for each."""
    try:
        if len(specs) == 1 and "=" not in specs[0]:
            return _size(specs[0])
        sizes = {}
        for spec in specs:
            name, value = _assignment(spec)
            sizes[name] = _size(value)
        return sizes
    except argparse.ArgumentTypeError as e:
        raise CalibrationError(f"{where}: --resolution: {e}") from e


def _provenance(method: str, sources: list[str], residuals: dict[str, dict[str, float]], notes: str) -> Provenance:
    return Provenance(
        method=method,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        software=f"mocapd {version('mocapd')}",
        sources=tuple(sources),
        notes=notes,
        residuals_px=residuals,
    )


def _calibrate_camera(
    name: str,
    size: tuple[int, int],
    control: dict[str, np.ndarray],
    image: dict[str, np.ndarray],
    args: argparse.Namespace,
) -> tuple[Camera, dlt.DLTFit, list[str], str | None]:
    ids = [i for i in control if i in image]
    xyz, uv = np.array([control[i] for i in ids]).reshape(-1, 3), np.array([image[i] for i in ids]).reshape(-1, 2)
    try:
        fit = dlt.calibrate(xyz, uv, args.method)
        lens_report = None
        if args.lens:
            comparison = dlt.compare_lens(xyz, uv, args.lens, start=fit)
            fit, lens_report = comparison.extended, comparison.describe()
        camera = Camera.from_dlt(name, size, fit.L, lens=fit.lens, rms_px=fit.rms_px)
    except CalibrationError as e:
        raise CalibrationError(f"camera {name}: {e}") from e
    behind = [i for i, d in zip(ids, camera.depth_mm(xyz)) if not d > 0]
    if behind:
        raise CalibrationError(
            f"camera {name}: control points {', '.join(behind)} come out behind the camera: "
            "image coordinates must have v pointing down (from the top-left pixel); if yours "
            "point up, use v' = height − 1 − v"
        )
    return camera, fit, ids, lens_report


def run_dlt(args: argparse.Namespace) -> int:
    control = read_points(args.control, ("x", "y", "z"), missing_ok=False)
    images: dict[str, str] = {}
    for name, path in args.image:
        if name in images:
            raise CalibrationError(f"--image: camera {name!r} is given twice")
        images[name] = path
    sizes = _resolution(args.resolution, "calibrate dlt")
    cameras, fits, residuals, views, sources = [], {}, {}, {}, [str(args.control)]
    for name, path in images.items():
        image = views[name] = read_points(path, ("u", "v"), missing_ok=True)
        unknown = sorted(set(image) - set(control))
        if unknown:
            raise CalibrationError(f"{path}: points {', '.join(unknown)} are not in {args.control}")
        size = sizes.get(name) if isinstance(sizes, dict) else sizes
        if size is None:
            raise CalibrationError(f"camera {name}: no --resolution {name}=WxH given")
        camera, fit, ids, lens_report = _calibrate_camera(name, size, control, image, args)
        cameras.append(camera)
        fits[name] = (fit, ids)
        residuals[name] = {i: float(r) for i, r in zip(ids, fit.residuals_px)}
        sources.append(str(path))
        if lens_report:
            print(f"{name}: {lens_report}")
    method = f"dlt-{args.method}" if not args.lens else f"dlt-{args.method}+extended-{args.lens}"
    calibration = Calibration(
        tuple(cameras),
        GCS(origin=f"the frame of the control points in {args.control}"),
        _provenance(method, sources, residuals, ""),
    )
    print(_table(fits))
    _warn(fits, args.warn_px)
    if len(cameras) >= 2:
        print(_reconstruction(calibration, control, list(views.values())))
    calfile.save(calibration, args.out)
    print(f"wrote {args.out}")
    return 0


def _table(fits: dict[str, tuple[dlt.DLTFit, list[str]]]) -> str:
    lines = [f"{'camera':12s} {'points':>6s} {'method':12s} {'rms px':>8s} {'max px':>8s}  point"]
    for name, (fit, ids) in fits.items():
        worst = int(np.argmax(fit.residuals_px))
        lines.append(
            f"{name:12s} {len(ids):6d} {fit.method:12s} {fit.rms_px:8.3f} {fit.residuals_px[worst]:8.3f}  {ids[worst]}"
        )
    return "\n".join(lines)


def _warn(fits: dict[str, tuple[dlt.DLTFit, list[str]]], warn_px: float) -> None:
    """Log a warning for each camera whose RMS is above ``warn_px`` or far above the other cameras'."""
    median = float(np.median([fit.rms_px for fit, _ in fits.values()]))
    for name, (fit, ids) in fits.items():
        worst = int(np.argmax(fit.residuals_px))
        hint = f"check its image points (largest residual: point {ids[worst]}, {fit.residuals_px[worst]:.2f} px)"
        if len(fits) >= 3 and fit.rms_px > RELATIVE_WARNING * median:
            log.warning(
                "camera %s: RMS %.2f px is %.1f times the median of the cameras (%.2f px): %s",
                name,
                fit.rms_px,
                fit.rms_px / median,
                median,
                hint,
            )
        elif fit.rms_px > warn_px:
            log.warning("camera %s: RMS %.2f px is above --warn-px %g px: %s", name, fit.rms_px, warn_px, hint)


def _reconstruction(
    calibration: Calibration, control: dict[str, np.ndarray], views: list[dict[str, np.ndarray]]
) -> str:
    """The control points triangulated from every camera that sees them (``views``: each camera's image points, in
    the calibration's order), against their coordinates."""
    ids = list(control)
    points2d = np.array([[view.get(i, (np.nan, np.nan)) for i in ids] for view in views])
    result = Triangulator.from_calibration(calibration).process(points2d)
    errors = np.linalg.norm(result.points_mm - np.array([control[i] for i in ids]), axis=1)
    ok = np.isfinite(errors)
    if not ok.any():
        return "no control point is seen by two cameras: no 3-D check"
    worst = int(np.nanargmax(errors))
    return (
        f"control points triangulated from the cameras ({ok.sum()} seen by 2 or more): 3-D error mean "
        f"{errors[ok].mean():.3f} mm, max {errors[worst]:.3f} mm (point {ids[worst]}); reprojection RMS median "
        f"{np.nanmedian(result.rms_px):.3f} px, ray distance median {np.nanmedian(result.ray_mm):.3f} mm"
    )


def run_import(args: argparse.Namespace) -> int:
    if args.format != "dlt" and len(args.files) != 1:
        raise CalibrationError(f"calibrate import {args.format}: expected one file, got {len(args.files)}")
    if args.format == "dlt":
        if not args.resolution:
            raise CalibrationError("calibrate import dlt: --resolution is required (DLT files do not hold it)")
        calibration = importers.read_dlt(
            args.files, _resolution(args.resolution, "calibrate import"), unit=args.unit or "mm", ids=args.id
        )
    elif args.format == "qtm":
        calibration = importers.read_qca(args.files[0])
    else:
        calibration = importers.read_camera_toml(args.files[0], unit=args.unit or "m")
    for c in calibration.cameras:
        x, y, z = c.center_mm
        print(
            f"{c.id}: {c.resolution[0]}x{c.resolution[1]} px, f {c.K[0, 0]:.1f} px, centre "
            f"({x:.1f}, {y:.1f}, {z:.1f}) mm" + ("" if c.rms_px is None else f", rms {c.rms_px:.3f} px")
        )
    calfile.save(calibration, args.out)
    print(f"wrote {args.out}")
    return 0


def _add_dlt(methods: argparse._SubParsersAction) -> None:
    p = methods.add_parser(
        "dlt",
        help="the DLT of each camera from control points with known coordinates",
        description="Calibrate each camera by the DLT from control points (CSV id,x,y,z in mm) "
        "and its image points (CSV id,u,v in px).",
    )
    p.add_argument("--control", required=True, help="control points, CSV id,x,y,z (mm)")
    p.add_argument(
        "--image",
        required=True,
        action="append",
        type=_assignment,
        metavar="CAM=IMAGEPOINTS.csv",
        help="a camera's image points, CSV id,u,v (px); give one per camera",
    )
    p.add_argument(
        "--resolution",
        required=True,
        action="append",
        metavar="[CAM=]WxH",
        help="image size in px: WxH for every camera, or CAM=WxH for each",
    )
    p.add_argument(
        "--method",
        choices=dlt.METHODS,
        default="normalized",
        help="normalized: homogeneous SVD (BMC, default); classic: L12 = 1 least squares (vaila)",
    )
    p.add_argument(
        "--lens",
        type=int,
        choices=(12, 14, 16),
        help="fit Marzan & Karara's lens terms (12, 14 or 16 parameters) and report whether they help",
    )
    p.add_argument(
        "--warn-px",
        type=positive,
        default=1.0,
        metavar="PX",
        help="warn about cameras whose RMS residual is above this (px, default 1)",
    )
    p.add_argument("--out", required=True, help="the calibration file to write (TOML)")
    p.set_defaults(func=run_dlt)


def _add_import(methods: argparse._SubParsersAction) -> None:
    p = methods.add_parser(
        "import",
        help="convert another tool's calibration into a mocapd calibration file",
        description="dlt: DLTdv or vaila coefficient files; qtm: a Qualisys .qca export; "
        "caliscope: caliscope's camera_array.toml or an anipose / Pose2Sim TOML.",
    )
    p.add_argument("format", choices=("dlt", "qtm", "caliscope"))
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--out", required=True, help="the calibration file to write (TOML)")
    p.add_argument("--resolution", action="append", metavar="[CAM=]WxH", help="image size (dlt only)")
    p.add_argument(
        "--unit",
        choices=tuple(importers.MM_PER_UNIT),
        help="the files' length unit (default: mm for dlt, m for caliscope)",
    )
    p.add_argument("--id", action="append", help="camera ids, in the files' order (dlt only)")
    p.set_defaults(func=run_import)


def add(methods: argparse._SubParsersAction) -> None:
    """Add ``calibrate dlt`` and ``calibrate import``."""
    _add_dlt(methods)
    _add_import(methods)
