"""A virtual camera rig: N cameras ringed around a capture volume, all looking into it.

A rig is described in TOML (``docs/simulator.md``) and built into calibrated cameras
(:class:`mocapd.daemon.rig.cameras.Camera`: K, world → camera R, t in mm, OpenCV distortion), exactly what a
calibration of a real rig gives. The default is 8 cameras of 1280×1024 px around a 4 m × 3 m × 2 m volume, Z up, at two
heights, with 1200 px focal length (a 6 mm lens on 5 µm pixels: about 56° across).

Rig TOML::

    cameras = 8                      # ring of N cameras, unless [[camera]] tables list them
    resolution = [1280, 1024]
    focal_px = 1200.0
    volume_mm = [4000.0, 3000.0, 2000.0]
    heights_mm = [2200.0, 2800.0]    # alternating around the ring
    margin_mm = 1000.0               # beyond the ellipse through the volume's corners
    distortion = [0.0, 0.0, 0.0, 0.0, 0.0]   # k1 k2 p1 p2 k3 (OpenCV order)
    [[camera]]                       # optional: explicit cameras instead of the ring
    id = "cam0"
    position_mm = [0.0, -3500.0, 2500.0]
    look_at_mm = [0.0, 0.0, 900.0]
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mocapd.daemon.core import config
from mocapd.daemon.rig.calfile import GCS, Calibration, Provenance
from mocapd.daemon.rig.cameras import Camera, look_at


@dataclasses.dataclass(frozen=True)
class CameraPlacement:
    id: str
    position_mm: tuple[float, float, float]
    look_at_mm: tuple[float, float, float] = (0.0, 0.0, 900.0)
    focal_px: float | None = None


@dataclasses.dataclass(frozen=True)
class RigSpec:
    cameras: int = config.setting(8, ge=1, le=64)
    resolution: tuple[int, int] = (1280, 1024)
    focal_px: float = config.setting(1200.0, gt=0)
    volume_mm: tuple[float, float, float] = config.setting((4000.0, 3000.0, 2000.0), gt=0)
    heights_mm: tuple[float, ...] = (2200.0, 2800.0)
    margin_mm: float = config.setting(1000.0, ge=0)
    look_at_height_mm: float = config.setting(900.0, ge=0)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    camera: tuple[CameraPlacement, ...] = ()


def build(spec: RigSpec) -> list[Camera]:
    """The cameras of ``spec``: its explicit ``[[camera]]`` list, or a ring of ``spec.cameras``. Each looks at its
    target level (its image rows horizontal), with the principal point at the image centre."""
    return [
        look_at(
            p.id,
            spec.resolution,
            np.array(p.position_mm),
            np.array(p.look_at_mm),
            f_px=p.focal_px or spec.focal_px,
            dist=np.array(spec.distortion),
        )
        for p in (spec.camera or ring(spec))
    ]


def ring(spec: RigSpec) -> tuple[CameraPlacement, ...]:
    """``spec.cameras`` placements evenly around an ellipse ``margin_mm`` outside the one through the volume's
    corners, alternating heights, each looking at a point on the volume's vertical axis; camera 0 is behind the
    volume (−Y)."""
    half = np.sqrt(2) * np.array(spec.volume_mm[:2]) / 2 + spec.margin_mm
    out = []
    for i in range(spec.cameras):
        angle = -np.pi / 2 + 2 * np.pi * i / spec.cameras
        pos = (half[0] * np.cos(angle), half[1] * np.sin(angle), spec.heights_mm[i % len(spec.heights_mm)])
        out.append(CameraPlacement(f"cam{i}", tuple(float(v) for v in pos), (0.0, 0.0, spec.look_at_height_mm)))
    return tuple(out)


def load_rig(path: str | Path | None = None) -> list[Camera]:
    """The rig of a TOML file, or the default rig."""
    return build(config.load(RigSpec, path) if path else RigSpec())


def calibration(cameras: list[Camera], *, notes: str = "") -> Calibration:
    """The calibration of a simulated rig, as a calibration of a real rig would give it (write it with
    ``mocapd.daemon.rig.calfile.save``: DLT coefficients plus K, R, t and distortion for every camera)."""
    return Calibration(
        tuple(cameras),
        GCS(origin="the centre of the capture volume, on the floor"),
        Provenance(method="simulated", software="mocapd sim", notes=notes),
    )
