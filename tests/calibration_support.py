"""Helpers of the calibration and triangulation tests: random cameras around a capture volume, random points in it."""

from __future__ import annotations

import json

import numpy as np
from conftest import TEST_DATA

from mocapd.daemon.rig.cameras import Camera, look_at

FIXTURES = TEST_DATA / "calibration"
CENTRE_MM = np.array([0.0, 0.0, 1000.0])
"""The capture volume: a 1.8 m cube around this centre."""
HALF_MM = 900.0


def fixture_json(name: str) -> dict:
    return json.loads((FIXTURES / name).read_text(encoding="utf-8"))


def random_rig(rng: np.random.Generator, n: int, *, skew: bool = False, dist: bool = False) -> list[Camera]:
    """``n`` cameras spread in azimuth around the volume (so that any two see it from directions at least ~20°
    apart), 3.5–5 m away, 5–50° up, rolled, aimed near its centre, f 800–2500 px, the principal point off-centre;
    with ``skew`` a skew of up to 2 % of f, with ``dist`` random OpenCV distortion."""
    cameras = []
    for i in range(n):
        azimuth = 2 * np.pi * i / n + rng.uniform(-0.3, 0.3) * (2 * np.pi / n) / 2
        elevation = np.radians(rng.uniform(5, 50))
        distance = rng.uniform(3500, 5000)
        centre = CENTRE_MM + distance * np.array(
            [np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)]
        )
        f = rng.uniform(800, 2500)
        base = look_at(
            f"cam{i}",
            (1920, 1080),
            centre,
            CENTRE_MM + rng.uniform(-200, 200, 3),
            f_px=f,
            principal_point_px=np.array([959.5, 539.5]) + rng.uniform(-40, 40, 2),
        )
        roll = rng.uniform(-0.3, 0.3)
        Rz = np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
        K = base.K.copy()
        K[1, 1] *= rng.uniform(0.98, 1.02)
        if skew:
            K[0, 1] = rng.uniform(-0.02, 0.02) * f
        coefficients = np.zeros(0)
        if dist:
            coefficients = np.array(
                [
                    rng.uniform(-0.3, 0.3),
                    rng.uniform(-0.1, 0.1),
                    rng.uniform(-2e-3, 2e-3),
                    rng.uniform(-2e-3, 2e-3),
                    rng.uniform(-0.02, 0.02),
                ]
            )
        cameras.append(Camera(base.id, base.resolution, K, Rz @ base.R, Rz @ base.t_mm, dist=coefficients))
    return cameras


def random_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) mm, uniform in the capture volume."""
    return CENTRE_MM + rng.uniform(-HALF_MM, HALF_MM, (n, 3))


def pinhole(P: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """(C, N, 2): the ideal projections of ``xyz`` (N, 3) through the camera matrices ``P`` (C, 3, 4)."""
    h = np.einsum("cij,nj->cni", P, np.column_stack([xyz, np.ones(len(xyz))]))
    return h[..., :2] / h[..., 2:]
