"""Helpers of the wand calibration tests: simulated rigs and captures, and how far a calibration is from the truth."""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.calibration.wand import Wand, WandSamples, label
from mocapd.daemon.rig.cameras import Camera
from mocapd.sim import rig
from mocapd.sim import wand as simwand

CORNER_TARGET_MM = (-2500.0, 2500.0, 900.0)
"""Camera 7 of the default ring, aimed here, sees only a corner of the volume (about 8 % of the wand frames)."""


def ring(n: int = 8, *, corner: bool = False, focal_px: float = 1200.0) -> list[Camera]:
    """The default sim ring of ``n`` cameras; with ``corner`` its last camera looks at :data:`CORNER_TARGET_MM`."""
    spec = rig.RigSpec(cameras=n, focal_px=focal_px)
    placements = list(rig.ring(spec))
    if corner:
        placements[-1] = dataclasses.replace(placements[-1], look_at_mm=CORNER_TARGET_MM)
    return rig.build(dataclasses.replace(spec, camera=tuple(placements)))


def samples(cameras: list[Camera], spec: simwand.WandSpec) -> tuple[WandSamples, simwand.Capture]:
    capture = simwand.wand_capture(cameras, spec)
    return label(Wand(spec.offsets_mm), cameras, np.arange(spec.frames), capture.centroids), capture


def angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (degrees) of the rotation between ``Ra`` and ``Rb``."""
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def pose_errors(truth: list[Camera], found: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """Per camera: the centre error (mm) and the orientation error (degrees) of ``found`` against ``truth``."""
    centres = np.array([np.linalg.norm(a.center_mm - b.center_mm) for a, b in zip(truth, found)])
    angles = np.array([angle_deg(a.R, b.R) for a, b in zip(truth, found)])
    return centres, angles


def relative_errors(truth: list[Camera], found: list[Camera], root: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pose_errors` with both rigs seen from camera ``root`` (for calibrations in a camera's frame)."""

    def from_root(cameras: list[Camera]) -> list[Camera]:
        R0, t0 = cameras[root].R, cameras[root].t_mm
        return [dataclasses.replace(c, R=c.R @ R0.T, t_mm=c.t_mm - c.R @ R0.T @ t0) for c in cameras]

    return pose_errors(from_root(truth), from_root(found))
