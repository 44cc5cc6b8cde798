"""``mocapd calibrate charuco``: one camera's intrinsics from images of a ChArUco board (docs/calibration.md).

``mocapd calibrate charuco IMAGE ... --camera ID --squares 7x5 --square-mm 40 --marker-mm 30 [--dictionary
DICT_4X4_50] [--legacy] --out intrinsics.toml``

It prints the RMS and the coverage feedback, and writes the camera (R = I, t = 0: no pose) into ``--out``; a camera
already in that file under another id is kept, so that one file collects the rig's intrinsics for
``calibrate wand --intrinsics``.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import cv2

from mocapd.daemon.calibration import charuco
from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig import calfile
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance

from .inputs import positive


def _squares(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"expected COLUMNSxROWS of squares (like 7x5), got {text!r}")
    return int(m.group(1)), int(m.group(2))


def run(args: argparse.Namespace) -> int:
    board = charuco.BoardSpec(args.squares, args.square_mm, args.marker_mm, args.dictionary, args.legacy).board()
    views, size = [], None
    for path in args.images:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise CalibrationError(f"{path}: not an image OpenCV can read")
        if size not in (None, image.shape[::-1]):
            raise CalibrationError(
                f"{path}: {image.shape[1]}x{image.shape[0]} px, unlike the first image's "
                f"{size[0]}x{size[1]}: give one camera's images"
            )
        size = image.shape[::-1]
        views.append(charuco.detect(image, board))
    camera = charuco.calibrate(args.camera, size, views)
    used = [v for v in views if v is not None]
    print(
        f"{args.camera}: {len(used)} of {len(views)} images used, RMS {camera.rms_px:.3f} px, f "
        f"{camera.K[0, 0]:.1f}, {camera.K[1, 1]:.1f} px, principal point ({camera.K[0, 2]:.1f}, "
        f"{camera.K[1, 2]:.1f}) px"
    )
    print(charuco.coverage_feedback(charuco.coverage(used, size)))
    others = ()
    if Path(args.out).exists():
        others = tuple(c for c in calfile.load(args.out).cameras if c.id != args.camera)
    provenance = Provenance(
        method="charuco-intrinsics", sources=tuple(str(p) for p in args.images), notes="intrinsics only: R = I, t = 0"
    )
    calfile.save(
        Calibration(
            others + (camera,), GCS(origin="none (intrinsics only)", up="unknown", anterior="unknown"), provenance
        ),
        args.out,
    )
    print(f"wrote {args.out}")
    return 0


def add(methods: argparse._SubParsersAction) -> None:
    """Add ``calibrate charuco``."""
    p = methods.add_parser(
        "charuco",
        help="one camera's intrinsics from images of a ChArUco board",
        description="Detect a ChArUco board in each image (OpenCV 5), calibrate the camera's K "
        "and distortion, say which parts of the image still lack views.",
    )
    p.add_argument("images", nargs="+", metavar="IMAGE")
    p.add_argument("--camera", required=True, help="the camera's id")
    p.add_argument("--squares", required=True, type=_squares, metavar="CxR", help="squares across and down")
    p.add_argument("--square-mm", required=True, type=positive, metavar="MM", help="the side of a square, mm")
    p.add_argument("--marker-mm", required=True, type=positive, metavar="MM", help="the side of an ArUco marker, mm")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="the ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--legacy", action="store_true", help="the board has OpenCV's pre-4.6 pattern")
    p.add_argument("--out", required=True, help="the calibration file to write or add the camera to (TOML)")
    p.set_defaults(func=run)
