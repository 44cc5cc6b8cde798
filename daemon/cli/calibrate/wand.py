"""``mocapd calibrate wand``: calibrate a rig's extrinsics from a wand capture (docs/calibration.md).

``mocapd calibrate wand INPUT --intrinsics CAL.toml --wand 0,150,500 [--lframe CENTROIDS.csv --lframe-geometry
LFRAME.csv] [--refine EARLIER.toml] [--refine-intrinsics] [--warn-px PX] [--report DIR] --out calibration.toml``

INPUT is the wand waved through the volume: a recorded session (docs/recording.md), or a centroid file as ``mocapd
reconstruct`` reads it (CSV ``camera,frame,u_px,v_px``, observed px); :func:`read_input` is the one place that reads
it. The intrinsics (K, distortion, resolution) come from a calibration file; its poses are not used. The L-frame's
geometry is CSV ``id,x,y,z`` (mm, marker centres in the GCS: Z up, Y anterior, X right). It prints the report's
summary and writes the calibration and the report (text and PNG pictures).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

import numpy as np

from mocapd.daemon.calibration import report, wandcal
from mocapd.daemon.calibration.wand import Wand, label
from mocapd.daemon.cli.reconstruct import read_centroids
from mocapd.daemon.core.errors import CalibrationError, ConfigError, SessionError
from mocapd.daemon.io.record.session import SessionReader
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import Calibration

from .inputs import positive, read_points

log = logging.getLogger(__name__)


def read_input(path: str | Path, intrinsics: Calibration) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """The frame numbers (F,) and the observed centroids ``[f][c]`` (n, 2) px, per camera of ``intrinsics`` (in its
    order), of the capture at ``path``: a centroid CSV, or a recorded session (docs/recording.md), whose frame sets
    give the frames and whose centroids are taken as observed (``raw_px``, before any undistortion).
    CalibrationError naming the file (and line) when it is bad."""
    if Path(path).is_dir():
        return _session_centroids(Path(path), intrinsics)
    pinhole = Calibration(tuple(dataclasses.replace(c, dist=np.zeros(0), lens=None) for c in intrinsics.cameras))
    try:
        return read_centroids(path, pinhole)  # a calibration without lens model: centroids as observed
    except ConfigError as e:
        raise CalibrationError(str(e)) from e


def _session_centroids(path: Path, intrinsics: Calibration) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    try:
        reader = SessionReader(path)
    except SessionError as e:
        raise CalibrationError(str(e)) from e
    missing = [cid for cid in intrinsics.ids if cid not in reader.manifest.cameras]
    if missing:
        raise CalibrationError(
            f"{path}: the session has no camera {', '.join(missing)} (it has {', '.join(reader.manifest.cameras)})"
        )
    frames, centroids, none = [], [], np.zeros((0, 2))
    for frame_set, _ in reader.frame_sets():
        present = {cid: c for cid, c in zip(frame_set.camera_ids, frame_set.centroids) if c is not None}
        frames.append(frame_set.frame)
        centroids.append([present[cid].raw_px if cid in present else none for cid in intrinsics.ids])
    if not frames:
        raise CalibrationError(f"{path}: the session holds no frame sets")
    return np.array(frames), centroids


def _offsets(text: str) -> Wand:
    try:
        return Wand(tuple(float(v) for v in text.split(",")))
    except (ValueError, CalibrationError) as e:
        raise argparse.ArgumentTypeError(
            f"expected the wand's marker positions along it, in mm, like 0,150,500: {e}"
        ) from e


def run(args: argparse.Namespace) -> int:
    intrinsics = calfile.load(args.intrinsics)
    frames, centroids = read_input(args.input, intrinsics)
    cameras = list(intrinsics.cameras)
    samples = label(args.wand, cameras, frames, centroids)
    lframe, sources = None, [str(args.input), str(args.intrinsics)]
    if (args.lframe is None) != (args.lframe_geometry is None):
        raise CalibrationError(
            "--lframe and --lframe-geometry go together: the L-frame's centroids and its marker positions"
        )
    if args.lframe is not None:
        geometry = read_points(args.lframe_geometry, ("x", "y", "z"), missing_ok=False)
        lframe = (read_input(args.lframe, intrinsics)[1], np.array(list(geometry.values())))
        sources += [str(args.lframe), str(args.lframe_geometry)]
    earlier = calfile.load(args.refine) if args.refine else None
    result = wandcal.calibrate(
        cameras,
        samples,
        lframe=lframe,
        refine_from=earlier,
        refine_intrinsics=args.refine_intrinsics,
        sources=tuple(sources),
    )
    summary = report.build(result, warn_px=args.warn_px)
    print(report.summary(summary))
    for warning in summary.warnings:
        log.warning("%s", warning)
    folder = Path(args.report) if args.report else Path(args.out).with_name(Path(args.out).stem + "-report")
    written = report.write(result, folder, summary)
    calfile.save(result.calibration, args.out)
    print(f"wrote {args.out} and the report in {folder} ({', '.join(p.name for p in written)})")
    return 0


def add(methods: argparse._SubParsersAction) -> None:
    """Add ``calibrate wand``."""
    p = methods.add_parser(
        "wand",
        help="the rig's extrinsics from a wand waved through the volume (and an L-frame)",
        description="Calibrate the rig's camera poses from a wand waved through the volume "
        "(bundle adjustment, no starting guess needed), put the floor's L-frame at "
        "the GCS, write the calibration and a report.",
    )
    p.add_argument(
        "input",
        metavar="INPUT",
        help="the wand capture: a recorded session (a directory) or a centroid CSV camera,frame,u_px,v_px",
    )
    p.add_argument(
        "--intrinsics",
        required=True,
        help="a calibration file with every camera's K, distortion and resolution (its poses are not used)",
    )
    p.add_argument(
        "--wand",
        required=True,
        type=_offsets,
        metavar="MM,MM[,MM]",
        help="the positions of the wand's 2 or 3 markers along it, mm (for example 0,150,500)",
    )
    p.add_argument("--lframe", help="the L-frame on the floor: a centroid CSV")
    p.add_argument(
        "--lframe-geometry", help="the L-frame's markers, CSV id,x,y,z (mm in the GCS: Z up, Y anterior, X right)"
    )
    p.add_argument("--refine", metavar="EARLIER.toml", help="start from this calibration of the same cameras")
    p.add_argument("--refine-intrinsics", action="store_true", help="also refine each camera's fx, fy, cx, cy, k1, k2")
    p.add_argument(
        "--warn-px",
        type=positive,
        default=1.0,
        metavar="PX",
        help="warn about cameras whose RMS is above this (px, default 1)",
    )
    p.add_argument("--report", metavar="DIR", help="the folder of the report (default: beside --out, named after it)")
    p.add_argument("--out", required=True, help="the calibration file to write (TOML)")
    p.set_defaults(func=run)
