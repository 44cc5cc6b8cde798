"""Calibrations people already have, read into a :class:`~.calfile.Calibration` (lengths converted to mm).

- DLT coefficient files (:func:`read_dlt`): DLTdv's ``*_DLTcoefs.csv`` (11 rows, one column per camera, no header)
  and vaila's ``.dlt3d`` (a header ``frame,...`` then rows ``frame, L1..L11``; one camera per file). The files hold no
  image size, so it is given. The coefficients are in the world unit of their control points, stated by the caller.
- Qualisys QTM's calibration export, ``.qca`` / ``.qca.txt`` (:func:`read_qca`): per camera the position (mm) and
  rotation of the camera, the intrinsics in 1/64 px of the sensor and the distortion. QTM's camera frame has y up and
  looks along −z; OpenCV's has y down and looks along +z, so R = diag(1, −1, −1) · R_qtm (as Pose2Sim converts it).
  The distortion coefficients are taken as they are, in OpenCV's order (k1, k2, p1, p2, k3). Pose2Sim divides them by
  64 as well, but its own checkerboard calibration of the demo's four cameras has k1 from −0.031 to −0.053, like the
  unscaled QTM values (−0.046 to −0.048), not like a 64th of them.
- caliscope's ``camera_array.toml`` and anipose's / Pose2Sim's calibration TOML (:func:`read_camera_toml`): OpenCV's
  model per camera, R as a 3×3 matrix (caliscope) or a Rodrigues vector (anipose), t in metres by default.
"""

from __future__ import annotations

import csv
import datetime
import logging
import tomllib
import xml.etree.ElementTree as ET
from importlib.metadata import version
from pathlib import Path

import cv2
import numpy as np

from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.rig.cameras import Camera

log = logging.getLogger(__name__)

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
_QTM_TO_OPENCV = np.diag([1.0, -1.0, -1.0])
"""QTM's camera axes (y up, looking along −z) to OpenCV's (y down, looking along +z)."""
_SUBPIXELS = 64.0
"""QTM's intrinsics are in 1/64 px of the sensor."""


def _provenance(method: str, sources: list[Path], notes: str) -> Provenance:
    return Provenance(
        method=method,
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        software=f"mocapd {version('mocapd')}",
        sources=tuple(str(p) for p in sources),
        notes=notes,
    )


def _scale(unit: str) -> float:
    try:
        return MM_PER_UNIT[unit]
    except KeyError:
        raise CalibrationError(f"unknown length unit {unit!r} (expected one of {', '.join(MM_PER_UNIT)})") from None


def read_dlt_coefficients(path: str | Path) -> list[np.ndarray]:
    """The DLT coefficients (11,) of each camera in a DLTdv or vaila file (module docstring)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = [[cell.strip() for cell in row] for row in csv.reader(f) if any(cell.strip() for cell in row)]
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read: {e}") from e
    if rows and rows[0][0].lower() == "frame":
        return [_vaila_row(path, rows[1:])]
    try:
        table = np.array(rows, dtype=float)
    except ValueError as e:
        raise ConfigError(f"{path}: expected numbers only (DLTdv: 11 rows, one column per camera) ({e})") from e
    if table.ndim != 2 or table.shape[0] != 11:
        raise ConfigError(
            f"{path}: expected 11 rows of DLT coefficients, one column per camera (DLTdv), or vaila's "
            f"'frame,L1,...,L11' rows; got {len(rows)} rows"
        )
    return list(table.T)


def _vaila_row(path: Path, rows: list[list[str]]) -> np.ndarray:
    try:
        values = np.array(rows, dtype=float)
    except ValueError as e:
        raise ConfigError(f"{path}: expected rows 'frame, L1, ..., L11' of numbers ({e})") from e
    if values.ndim != 2 or values.shape[1] != 12:
        raise ConfigError(f"{path}: expected rows of 12 numbers (frame, L1..L11), got {values.shape}")
    values = values[np.isfinite(values).all(axis=1), 1:]
    if len(values) == 0:
        raise ConfigError(f"{path}: no row without NaN")
    if not np.all(values == values[0]):
        raise ConfigError(f"{path}: its rows hold different calibrations; mocapd's cameras are fixed (one per file)")
    return values[0]


def read_dlt(
    paths: list[str | Path],
    resolution: dict[str, tuple[int, int]] | tuple[int, int],
    *,
    unit: str = "mm",
    ids: list[str] | None = None,
) -> Calibration:
    """A calibration from DLT coefficient files whose world unit is ``unit`` (mm, cm or m). Cameras are named
    ``ids`` if given, else after the file (with ``_1``, ``_2``... for DLTdv's several cameras per file).
    ``resolution``: (w, h) px for every camera, or camera id → (w, h)."""
    mm = _scale(unit)
    named: list[tuple[str, np.ndarray]] = []
    for path in map(Path, paths):
        coefficients = read_dlt_coefficients(path)
        stem = path.name.split(".")[0]
        named += [(stem if len(coefficients) == 1 else f"{stem}_{k + 1}", L) for k, L in enumerate(coefficients)]
    if ids is not None:
        if len(ids) != len(named):
            raise CalibrationError(f"{len(ids)} camera ids for the {len(named)} cameras of the files")
        named = [(i, L) for i, (_, L) in zip(ids, named)]
    cameras = []
    for camera_id, L in named:
        L = L.copy()
        L[[0, 1, 2, 4, 5, 6, 8, 9, 10]] /= mm  # the coefficients of X, Y, Z: per unit → per mm
        size = resolution.get(camera_id) if isinstance(resolution, dict) else resolution
        if size is None:
            raise CalibrationError(f"camera {camera_id}: no resolution given (DLT files do not hold it)")
        cameras.append(Camera.from_dlt(camera_id, size, L))
    return Calibration(
        tuple(cameras),
        GCS(origin="the control points' frame of the imported DLT calibration", up="unknown", anterior="unknown"),
        _provenance("import-dlt", [Path(p) for p in paths], f"DLT coefficients, world in {unit}"),
    )


def _attributes(element: ET.Element | None, names: tuple[str, ...], where: str) -> list[float]:
    if element is None:
        raise ConfigError(f"{where}: missing")
    try:
        return [float(element.attrib[name]) for name in names]
    except KeyError as e:
        raise ConfigError(f"{where}: missing the attribute {e.args[0]}") from e
    except ValueError as e:
        raise ConfigError(f"{where}: expected numbers ({e})") from e


def read_qca(path: str | Path) -> Calibration:
    """A calibration from Qualisys QTM's export (module docstring). Inactive cameras are left out."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise ConfigError(f"{path}: not a readable QTM calibration export: {e}") from e
    cameras, residuals = [], []
    for i, element in enumerate(root.findall("cameras/camera")):
        camera_id = element.get("serial") or f"camera{i + 1}"
        where = f"{path}: camera {camera_id}"
        if element.get("active", "1") != "1":
            log.info("%s: inactive, left out", where)
            continue
        if element.get("viewrotation", "0") != "0":
            raise CalibrationError(
                f"{where}: viewrotation {element.get('viewrotation')} (a rotated image) is not supported"
            )
        left, top, right, bottom = _attributes(
            element.find("fov_video"), ("left", "top", "right", "bottom"), f"{where}: fov_video"
        )
        fu, fv, cu, cv, skew = _attributes(
            element.find("intrinsic"),
            ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV", "skew"),
            f"{where}: intrinsic",
        )
        if skew != 0:
            raise CalibrationError(f"{where}: a non-zero skew is not supported")
        dist = _attributes(
            element.find("intrinsic"),
            (
                "radialDistortion1",
                "radialDistortion2",
                "tangentalDistortion1",
                "tangentalDistortion2",
                "radialDistortion3",
            ),
            f"{where}: intrinsic",
        )
        transform = _attributes(
            element.find("transform"),
            ("x", "y", "z") + tuple(f"r{r}{c}" for r in "123" for c in "123"),
            f"{where}: transform",
        )
        K = np.array(
            [
                [fu / _SUBPIXELS, 0.0, cu / _SUBPIXELS - left],
                [0.0, fv / _SUBPIXELS, cv / _SUBPIXELS - top],
                [0.0, 0.0, 1.0],
            ]
        )
        R = _QTM_TO_OPENCV @ np.array(transform[3:]).reshape(3, 3)
        resolution = (int(right - left + 1), int(bottom - top + 1))
        try:
            cameras.append(Camera(camera_id, resolution, K, R, -R @ np.array(transform[:3]), dist=np.array(dist)))
        except CalibrationError as e:
            raise CalibrationError(f"{path}: {e}") from e
        residuals.append(f"{camera_id} {element.get('avg-residual', '?')}")
    if not cameras:
        raise ConfigError(f"{path}: no active camera in cameras/camera")
    notes = "QTM avg-residual per camera (QTM's figure, not px): " + ", ".join(residuals)
    return Calibration(
        tuple(cameras),
        GCS(origin="QTM's global coordinate system", up="+Z", anterior="unknown"),
        _provenance("import-qtm", [path], notes),
    )


def read_camera_toml(path: str | Path, *, unit: str = "m") -> Calibration:
    """A calibration from caliscope's ``camera_array.toml`` or an anipose / Pose2Sim calibration TOML, whose lengths
    are in ``unit`` (metres by default, as both write them). Cameras marked ``ignore = true`` are left out."""
    path = Path(path)
    mm = _scale(unit)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: not a readable TOML file: {e}") from e
    if isinstance(data.get("cameras"), dict):
        tables = [(f"cameras.{k}", str(v.get("cam_id", k)), v) for k, v in data["cameras"].items()]
        method = "import-caliscope"
    else:
        tables = [(k, str(v.get("name", k)), v) for k, v in data.items() if isinstance(v, dict) and "matrix" in v]
        method = "import-anipose"
    cameras = []
    for key, camera_id, table in tables:
        where = f"{path}: {key}"
        if table.get("ignore", False):
            log.info("%s: ignore = true, left out", where)
            continue
        if table.get("fisheye", False):
            raise CalibrationError(f"{where}: the fisheye model is not supported")
        try:
            size, K, dist = table["size"], table["matrix"], table["distortions"]
            rotation, translation = np.array(table["rotation"], dtype=float), np.array(table["translation"], float)
        except KeyError as e:
            raise ConfigError(f"{where}: missing the key {e.args[0]!r}") from e
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: rotation and translation must be arrays of numbers ({e})") from e
        if rotation.shape == (3,):
            rotation = cv2.Rodrigues(rotation)[0]
        error = table.get("error")
        try:
            cameras.append(
                Camera(
                    camera_id,
                    (int(size[0]), int(size[1])),
                    K,
                    rotation,
                    translation * mm,
                    dist=np.array(dist, dtype=float),
                    rms_px=None if error is None else float(error),
                )
            )
        except CalibrationError as e:
            raise CalibrationError(f"{where}: {e}") from e
    if not cameras:
        raise ConfigError(f"{path}: no camera table (expected [cameras.N] or [cam_N] tables with a 'matrix')")
    return Calibration(
        tuple(cameras),
        GCS(origin=f"the world frame of {path.name}", up="unknown", anterior="unknown"),
        _provenance(method, [path], f"OpenCV camera model, lengths in {unit}"),
    )
