"""The calibration file: a camera rig in TOML, readable and writable by people and other tools (docs/calibration.md).

Lengths are mm and image coordinates px (OpenCV's convention: (0, 0) is the centre of the top-left pixel, u right,
v down). One ``[[camera]]`` table per camera holds ``id``, ``resolution = [w, h]`` and either the 11 DLT coefficients
``dlt``, or ``K``, ``R`` (world → camera) and ``t`` (mm, the world origin in camera coordinates), or both (they must
then agree to :data:`AGREEMENT_PX`; K, R, t are used). The other form is derived. ``dist`` holds OpenCV's distortion
coefficients, ``lens`` Marzan & Karara's DLT lens terms L12..L16, ``rms_px`` the calibration's residual. ``[gcs]``
says how the world frame lies in the lab and ``[provenance]`` how the calibration was made: method, date, software,
source files, notes, and the residual of each control point in each camera (``[provenance.residuals_px.CAMERA]``).

The file is read with :mod:`mocapd.daemon.core.config`, so that a wrong type or a bad value is a ConfigError naming the
file, the key path and what was expected, like every other mocapd file. Other tools write keys of their own
(``units``, a camera's ``position``): unlike the other mocapd files, a calibration file may hold keys mocapd does not
use, and loading it logs one warning naming them all; a near miss of a known key (``dsit``, ``T`` for ``t``:
:data:`mocapd.daemon.core.config.NEAR_MISS`) is still an error, which names the key meant.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import logging
import math
import re
import tomllib
import types
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.core.errors import CalibrationError, ConfigError

from . import dlt as dltmath
from .cameras import Camera, decompose

log = logging.getLogger(__name__)

AGREEMENT_PX = 0.01
"""A camera given both as ``dlt`` and as K, R, t: the two must project points in front of it to within this (px)."""

Row3 = tuple[float, float, float]
Matrix3 = tuple[Row3, Row3, Row3]
Axis = Literal["+X", "-X", "+Y", "-Y", "+Z", "-Z", "unknown"]


@dataclasses.dataclass(frozen=True)
class GCS:
    """``[gcs]``: the world frame of the calibration. mocapd's GCS (DESIGN.md) has Z up, Y anterior and X to the
    right, in mm: ``up = "+Z"``, ``anterior = "+Y"``. A frame whose axes are not known (a calibration imported from a
    tool whose world is one of its cameras) says ``"unknown"``. ``origin`` describes the origin in words."""

    units: Literal["mm"] = "mm"
    origin: str = ""
    up: Axis = "+Z"
    anterior: Axis = "+Y"

    def __post_init__(self) -> None:
        if "unknown" not in (self.up, self.anterior) and self.up[1] == self.anterior[1]:
            raise ValueError(f"up ({self.up}) and anterior ({self.anterior}) must be different axes")


@dataclasses.dataclass(frozen=True)
class Provenance:
    """``[provenance]``: how the calibration was made. ``method`` is for example ``dlt-normalized``, ``dlt-classic``,
    ``dlt-extended-16``, ``import-dlt``, ``import-qtm``, ``import-caliscope``; ``date`` ISO 8601; ``residuals_px``
    camera id → control point id → residual (px)."""

    method: str = "unknown"
    date: str = ""
    software: str = ""
    sources: tuple[str, ...] = ()
    notes: str = ""
    residuals_px: Mapping[str, Mapping[str, float]] = dataclasses.field(
        default_factory=lambda: types.MappingProxyType({})
    )

    def __post_init__(self) -> None:
        if self.date:
            try:
                datetime.datetime.fromisoformat(self.date)
            except ValueError as e:
                raise ValueError(f"date: expected an ISO 8601 date and time, got {self.date!r}") from e


@dataclasses.dataclass(frozen=True)
class CameraTable:
    """One ``[[camera]]`` table as written in the file; ``camera`` is the :class:`Camera` it describes."""

    id: str
    resolution: tuple[int, int] = config.setting(gt=0)
    dlt: tuple[float, ...] | None = None
    K: Matrix3 | None = None
    R: Matrix3 | None = None
    t: Row3 | None = None
    dist: tuple[float, ...] = ()
    lens: tuple[float, ...] | None = None
    rms_px: float | None = config.setting(None, ge=0)
    camera: Camera = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "camera", self._camera())
        except CalibrationError as e:
            raise ValueError(str(e)) from e

    def _camera(self) -> Camera:
        if self.dlt is not None and len(self.dlt) != 11:
            raise CalibrationError(f"dlt: expected the 11 coefficients L1..L11, got {len(self.dlt)} numbers")
        if self.lens is not None and len(self.lens) != 5:
            raise CalibrationError(f"lens: expected the 5 terms L12..L16, got {len(self.lens)} numbers")
        given = [k for k in ("K", "R", "t") if getattr(self, k) is not None]
        if given and len(given) < 3:
            missing = ", ".join(k for k in ("K", "R", "t") if k not in given)
            raise CalibrationError(f"K, R and t go together: {missing} missing")
        if self.dlt is None and not given:
            raise CalibrationError("expected dlt (the 11 DLT coefficients) or K, R and t")
        K, R, t = (self.K, self.R, self.t) if given else decompose(dltmath.to_matrix(self.dlt))
        camera = Camera(
            self.id,
            self.resolution,
            K,
            R,
            t,
            dist=np.array(self.dist, dtype=float),
            lens=None if self.lens is None else np.array(self.lens),
            rms_px=self.rms_px,
        )
        if given and self.dlt is not None:
            error = disagreement_px(camera, np.array(self.dlt))
            if not error <= AGREEMENT_PX:
                raise CalibrationError(
                    f"dlt and K, R, t describe different cameras: they project points up to "
                    f"{error:.3g} px apart (expected ≤ {AGREEMENT_PX} px)"
                )
        return camera


def disagreement_px(camera: Camera, L: np.ndarray) -> float:
    """The largest distance (px) between the pinhole projections of ``camera`` and of the DLT ``L`` (11,) over points
    that ``camera`` sees on a 5×5 grid over its image, at the depth of the world origin (or 1 m when it is behind)."""
    w, h = camera.resolution
    u, v = np.meshgrid(np.linspace(0, w - 1, 5), np.linspace(0, h - 1, 5))
    depth = camera.t_mm[2] if camera.t_mm[2] > 0 else 1000.0
    rays = np.column_stack([camera.normalize(np.column_stack([u.ravel(), v.ravel()])), np.ones(u.size)])
    xyz = (rays * depth - camera.t_mm) @ camera.R
    ideal = (rays[:, :2] @ camera.K[:2, :2].T) + camera.K[:2, 2]
    return float(np.max(np.linalg.norm(dltmath.project(L, xyz) - ideal, axis=1)))


@dataclasses.dataclass(frozen=True)
class CalibrationTable:
    """The whole file as written."""

    version: Literal[1] = 1
    gcs: GCS = GCS()
    provenance: Provenance = Provenance()
    camera: tuple[CameraTable, ...] = ()

    def __post_init__(self) -> None:
        if not self.camera:
            raise ValueError("no [[camera]] table: expected one per camera")
        seen: set[str] = set()
        for i, table in enumerate(self.camera):
            if table.id in seen:
                raise ValueError(f"camera[{i}]: id {table.id!r} is used by another camera")
            seen.add(table.id)


@dataclasses.dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated camera rig: the cameras (in the order of the file), the GCS and the provenance."""

    cameras: tuple[Camera, ...]
    gcs: GCS = GCS()
    provenance: Provenance = Provenance()

    def __post_init__(self) -> None:
        if not self.cameras:
            raise CalibrationError("a calibration needs at least one camera")
        ids = [c.id for c in self.cameras]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise CalibrationError(f"camera ids used twice: {', '.join(twice)}")

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(c.id for c in self.cameras)

    def camera(self, camera_id: str) -> Camera:
        for c in self.cameras:
            if c.id == camera_id:
                return c
        raise CalibrationError(f"no camera {camera_id!r} in the calibration (cameras: {', '.join(self.ids)})")

    def running(self, ids: Sequence[str], source: str | Path) -> Calibration:
        """This calibration reduced to the cameras ``ids``, in that order (the cameras a daemon runs); a
        CalibrationError naming ``source`` and the cameras it lacks."""
        missing = [cid for cid in ids if cid not in self.ids]
        if missing:
            raise CalibrationError(
                f"{source}: no camera {', '.join(missing)} in the calibration (it has {', '.join(self.ids)})"
            )
        return dataclasses.replace(self, cameras=tuple(self.camera(cid) for cid in ids))

    @property
    def P(self) -> np.ndarray:
        """(C, 3, 4): every camera's K [R | t], whose last row gives the depth in mm."""
        return np.stack([c.P for c in self.cameras])

    def project(self, xyz_mm: np.ndarray) -> np.ndarray:
        """(C, N, 2) px: the observed image points of the world points ``xyz_mm`` (N, 3) in every camera; NaN behind."""
        return np.stack([c.project(xyz_mm) for c in self.cameras])

    def undistort(self, points2d: np.ndarray) -> np.ndarray:
        """(C, N, 2) px: the ideal image points of the observed ``points2d`` (C, N, 2) px; NaN stays NaN."""
        return np.stack([c.undistort(p) for c, p in zip(self.cameras, np.asarray(points2d, dtype=float))])


def load(path: str | Path) -> Calibration:
    """Read a calibration file; ConfigError naming the file and key when it is invalid."""
    return _calibration(
        functools.partial(config.load, CalibrationTable, path),
        str(path),
        lambda: Path(path).read_text(encoding="utf-8"),
    )


def loads(text: str, *, source: str) -> Calibration:
    """Parse calibration TOML ``text``; ``source`` names it in error messages."""
    return _calibration(functools.partial(config.loads, CalibrationTable, text, source=source), source, lambda: text)


def _non_finite(value: object, path: str = "") -> tuple[str, float] | None:
    """The key path (``camera[0].t[1]``) and value of the first NaN or infinity in parsed TOML ``value``."""
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, item in items:
        found = _non_finite(item, f"{path}[{key}]" if isinstance(key, int) else f"{path}.{key}" if path else key)
        if found:
            return found
    return None


def _calibration(read: Callable[..., CalibrationTable], source: str, text: Callable[[], str]) -> Calibration:
    """The calibration that ``read(ignored=[])`` gives; the keys it ignored are logged even when it then fails, as
    a key that was meant for mocapd (a misspelt ``dlt``) may be the cause. A NaN or an infinity (TOML has them)
    is named as such, rather than as the array around it being of the wrong shape."""
    ignored: list[str] = []
    try:
        table = read(ignored=ignored)
    except ConfigError as e:
        try:
            found = _non_finite(tomllib.loads(text()))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            found = None
        if found is None:
            raise
        raise ConfigError(
            f"{source}: {found[0]}: {found[1]} is not a finite number (a calibration holds finite numbers only)"
        ) from e
    finally:
        if ignored:
            log.warning("%s: ignoring keys mocapd does not use: %s", source, ", ".join(ignored))
    return Calibration(tuple(t.camera for t in table.camera), table.gcs, table.provenance)


def save(calibration: Calibration, path: str | Path) -> None:
    """Write ``calibration`` to ``path`` (:func:`dumps`)."""
    path = Path(path)
    try:
        path.write_text(dumps(calibration), encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot write the calibration: {e.strerror}") from e


_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else config.toml_value(key)


def _matrix(name: str, rows: np.ndarray) -> list[str]:
    return [f"{name} = ["] + [f"  {config.toml_value(row)}," for row in rows.tolist()] + ["]"]


def dumps(calibration: Calibration) -> str:
    """The calibration as TOML text; every float is written exactly, so :func:`loads` gives the same cameras."""
    g, p = calibration.gcs, calibration.provenance
    lines = [
        "# mocapd calibration (docs/calibration.md). Lengths in mm; image coordinates in px, (0, 0) at the",
        "# centre of the top-left pixel, u right, v down. x_cam = R X + t (R world -> camera), [u v 1] ~ K x_cam.",
        "version = 1",
        "",
        "[gcs]",
    ]
    lines += [f"{f.name} = {config.toml_value(getattr(g, f.name))}" for f in dataclasses.fields(g)]
    lines += ["", "[provenance]"]
    lines += [
        f"{name} = {config.toml_value(getattr(p, name))}" for name in ("method", "date", "software", "sources", "notes")
    ]
    for camera_id, residuals in p.residuals_px.items():
        lines += ["", f"[provenance.residuals_px.{_key(camera_id)}]"]
        lines += [f"{_key(point)} = {config.toml_value(float(px))}" for point, px in residuals.items()]
    for c in calibration.cameras:
        lines += [
            "",
            "[[camera]]",
            f"id = {config.toml_value(c.id)}",
            f"resolution = {config.toml_value(list(c.resolution))}",
        ]
        if c.rms_px is not None:
            lines.append(f"rms_px = {config.toml_value(float(c.rms_px))}")
        try:
            lines.append(f"dlt = {config.toml_value(c.dlt)}")
        except CalibrationError:
            lines.append("# no dlt: the world origin lies in this camera's principal plane (L12 = 1 is impossible)")
        lines += _matrix("K", c.K) + _matrix("R", c.R)
        lines += [f"t = {config.toml_value(c.t_mm)}", f"dist = {config.toml_value(c.dist)}"]
        if c.lens is not None:
            lines.append(f"lens = {config.toml_value(c.lens)}")
    return "\n".join(lines) + "\n"
