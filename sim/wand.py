"""A simulated wand calibration: a wand waved through the capture volume, then an L-frame laid on the floor.

The wand is a rigid bar with collinear markers at ``offsets_mm`` along it (default 0, 150 and 500 mm: a 500 mm wand
whose middle marker is nearer one end, so that each camera can tell the ends apart). Its middle point follows a
smooth random path through the volume (a sum of sinusoids per axis, seeded) and its direction turns smoothly through
every orientation (azimuth sweeping round, elevation oscillating by up to ±70°).

The centroids are the markers' projections through each camera (``Camera.project``: the lens model included) plus
Gaussian noise of ``noise_px`` per coordinate; pixels are not rendered. A camera sees a marker when it projects into
the image (the image of the marker's centre) in front of the camera. A fraction ``wrong`` of the marker observations
is replaced by a wrong detection, a point drawn uniformly over the image (a stray reflection in place of the marker).
Each camera's centroids of one frame come in a random order, as a detector gives them.

The L-frame is static for ``frames`` frames: its markers (GCS coordinates, mm, marker centres) are projected the same
way, with fresh noise in every frame.

Everything is deterministic given the seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.calibration.cameras import Camera

DEFAULT_WAND_MM = (0.0, 150.0, 500.0)
"""Marker positions along the default wand, mm."""
DEFAULT_LFRAME_MM = ((0.0, 0.0, 7.0), (400.0, 0.0, 7.0), (0.0, 300.0, 7.0), (0.0, 750.0, 7.0))
"""The default L-frame's marker centres in the GCS, mm: the corner at the origin, the short arm along +X (right),
the long arm along +Y (anterior), 7 mm up (the marker radius). Its six distances are all different."""


@dataclasses.dataclass(frozen=True)
class WandSpec:
    """The wand capture. ``volume_mm`` (3,) the box the wand's middle moves in, centred on the floor's origin;
    ``rate_hz`` the frame rate; ``noise_px`` the centroid noise (px per coordinate); ``wrong`` the fraction of
    marker observations replaced by a wrong detection."""

    frames: int = 2000
    offsets_mm: tuple[float, ...] = DEFAULT_WAND_MM
    volume_mm: tuple[float, float, float] = (3600.0, 2600.0, 1800.0)
    floor_clearance_mm: float = 150.0
    rate_hz: float = 100.0
    noise_px: float = 0.1
    wrong: float = 0.0
    seed: int = 0


@dataclasses.dataclass(frozen=True, eq=False)
class Capture:
    """Simulated centroids: ``centroids[f][c]`` (n, 2) px, the observed centroids of camera c in frame f (in a random
    order); ``markers_mm`` (F, M, 3) the true marker positions; ``camera_ids`` in the order of ``c``."""

    camera_ids: tuple[str, ...]
    centroids: list[list[np.ndarray]]
    markers_mm: np.ndarray


def _smooth(rng: np.random.Generator, t_s: np.ndarray, periods_s: tuple[float, float]) -> np.ndarray:
    """(F,) a smooth random signal in [−1, 1]: three sinusoids of random periods in ``periods_s`` and phases."""
    periods = rng.uniform(*periods_s, 3)
    phases = rng.uniform(0, 2 * np.pi, 3)
    weights = rng.dirichlet(np.ones(3))
    return (weights[:, None] * np.sin(2 * np.pi * t_s[None] / periods[:, None] + phases[:, None])).sum(axis=0)


def wand_path(spec: WandSpec) -> np.ndarray:
    """(F, M, 3) mm: the wand's markers over the capture (see the module docstring)."""
    rng = np.random.default_rng([spec.seed, 1])
    t = np.arange(spec.frames) / spec.rate_hz
    half = np.array(spec.volume_mm) / 2
    middle = np.column_stack([half[i] * _smooth(rng, t, (4.0, 11.0)) for i in range(3)])
    middle[:, 2] = spec.floor_clearance_mm + (spec.volume_mm[2] - spec.floor_clearance_mm) * (middle[:, 2] / half[2]
                                                                                              + 1) / 2
    azimuth = 2 * np.pi * t / rng.uniform(5.0, 8.0) + rng.uniform(0, 2 * np.pi)
    elevation = np.radians(70) * _smooth(rng, t, (2.0, 5.0))
    direction = np.column_stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                 np.sin(elevation)])
    offsets = np.array(spec.offsets_mm) - np.mean([min(spec.offsets_mm), max(spec.offsets_mm)])
    return middle[:, None] + offsets[None, :, None] * direction[:, None]


def observe(cameras: list[Camera], markers_mm: np.ndarray, *, noise_px: float, wrong: float = 0.0,
            seed: int = 0) -> list[list[np.ndarray]]:
    """The centroids ``[f][c]`` (n, 2) px of the markers ``markers_mm`` (F, M, 3) in ``cameras``: projected,
    noisy, cut by the image, a fraction ``wrong`` replaced by random points, shuffled (module docstring)."""
    rng = np.random.default_rng([seed, 2])
    F, M, _ = markers_mm.shape
    out: list[list[np.ndarray]] = [[] for _ in range(F)]
    for camera in cameras:
        w, h = camera.resolution
        uv = camera.project(markers_mm.reshape(-1, 3)).reshape(F, M, 2)
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        seen = (np.isfinite(uv).all(axis=2) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= w - 0.5)
                & (uv[..., 1] >= -0.5) & (uv[..., 1] <= h - 0.5))
        stray = seen & (rng.random((F, M)) < wrong)
        uv[stray] = rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), (int(stray.sum()), 2))
        for f in range(F):
            out[f].append(rng.permutation(uv[f, seen[f]]))
    return out


def wand_capture(cameras: list[Camera], spec: WandSpec = WandSpec()) -> Capture:
    """The wand capture of ``spec`` seen by ``cameras``."""
    markers = wand_path(spec)
    return Capture(tuple(c.id for c in cameras),
                   observe(cameras, markers, noise_px=spec.noise_px, wrong=spec.wrong, seed=spec.seed), markers)


def lframe_capture(cameras: list[Camera], *, markers_mm=DEFAULT_LFRAME_MM, frames: int = 50, noise_px: float = 0.1,
                   seed: int = 0) -> Capture:
    """``frames`` frames of the static L-frame with markers at ``markers_mm`` (M, 3) in the GCS."""
    markers = np.broadcast_to(np.asarray(markers_mm, dtype=float), (frames, len(markers_mm), 3))
    return Capture(tuple(c.id for c in cameras), observe(cameras, markers, noise_px=noise_px, seed=seed + 1),
                   markers.copy())
