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

The live world (``sim/world.py``, ``scene = "wand"``) waves the same wand along the same path in real time
(:class:`WandScene`, :class:`LiveWand`), after showing the L-frame: its cameras render it, and the daemon detects it.

Everything is deterministic given the seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mocapd.daemon.calibration import ground
from mocapd.daemon.calibration.wand import DEFAULT_OFFSETS_MM, Wand
from mocapd.daemon.core import config
from mocapd.daemon.core.errors import CalibrationError, ConfigError
from mocapd.daemon.rig.cameras import Camera

DEFAULT_WAND_MM = DEFAULT_OFFSETS_MM
"""Marker positions along the default wand, mm (:data:`mocapd.daemon.calibration.wand.DEFAULT_OFFSETS_MM`)."""
DEFAULT_LFRAME_MM = ground.DEFAULT_LFRAME_MM
"""The default L-frame's marker centres in the GCS, mm (:data:`mocapd.daemon.calibration.ground.DEFAULT_LFRAME_MM`:
the corner at the origin, the short arm along +X, the long arm along +Y, 7 mm up)."""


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


class _Smooth:
    """A smooth random signal in [−1, 1]: three sinusoids of random periods in ``periods_s`` (s), phases and
    weights, drawn from ``rng`` once."""

    def __init__(self, rng: np.random.Generator, periods_s: tuple[float, float]):
        self.periods = rng.uniform(*periods_s, 3)
        self.phases = rng.uniform(0, 2 * np.pi, 3)
        self.weights = rng.dirichlet(np.ones(3))

    def __call__(self, t_s: np.ndarray) -> np.ndarray:
        """(T,) the signal at the times ``t_s`` (T,) s."""
        t_s = np.asarray(t_s, dtype=float)
        return (
            self.weights[:, None] * np.sin(2 * np.pi * t_s[None] / self.periods[:, None] + self.phases[:, None])
        ).sum(axis=0)


class WandPath:
    """The path of the wand of ``spec`` (its ``offsets_mm``, ``volume_mm``, ``floor_clearance_mm`` and ``seed``; not
    its frames or rate): :meth:`at` gives its markers at any time since the waving began, so that the offline capture
    (:func:`wand_path`, frame by frame) and the live world (:class:`LiveWand`, at each exposure) wave the same wand
    along the same path."""

    def __init__(self, spec: WandSpec):
        rng = np.random.default_rng([spec.seed, 1])
        self.spec = spec
        self._middle = [_Smooth(rng, (4.0, 11.0)) for _ in range(3)]
        self._azimuth_period_s = rng.uniform(5.0, 8.0)
        self._azimuth_phase = rng.uniform(0, 2 * np.pi)
        self._elevation = _Smooth(rng, (2.0, 5.0))

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """(T, M, 3) mm: the wand's markers at the times ``t_s`` (T,) s (see the module docstring)."""
        spec, t = self.spec, np.asarray(t_s, dtype=float)
        half = np.array(spec.volume_mm) / 2
        middle = np.column_stack([half[i] * self._middle[i](t) for i in range(3)])
        middle[:, 2] = (
            spec.floor_clearance_mm + (spec.volume_mm[2] - spec.floor_clearance_mm) * (middle[:, 2] / half[2] + 1) / 2
        )
        azimuth = 2 * np.pi * t / self._azimuth_period_s + self._azimuth_phase
        elevation = np.radians(70) * self._elevation(t)
        direction = np.column_stack(
            [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
        )
        offsets = np.array(spec.offsets_mm) - np.mean([min(spec.offsets_mm), max(spec.offsets_mm)])
        return middle[:, None] + offsets[None, :, None] * direction[:, None]


def wand_path(spec: WandSpec) -> np.ndarray:
    """(F, M, 3) mm: the wand's markers over the capture's frames (see the module docstring)."""
    return WandPath(spec).at(np.arange(spec.frames) / spec.rate_hz)


def observe(
    cameras: list[Camera], markers_mm: np.ndarray, *, noise_px: float, wrong: float = 0.0, seed: int = 0
) -> list[list[np.ndarray]]:
    """The centroids ``[f][c]`` (n, 2) px of the markers ``markers_mm`` (F, M, 3) in ``cameras``: projected,
    noisy, cut by the image, a fraction ``wrong`` replaced by random points, shuffled (module docstring)."""
    rng = np.random.default_rng([seed, 2])
    F, M, _ = markers_mm.shape
    out: list[list[np.ndarray]] = [[] for _ in range(F)]
    for camera in cameras:
        w, h = camera.resolution
        uv = camera.project(markers_mm.reshape(-1, 3)).reshape(F, M, 2)
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        seen = (
            np.isfinite(uv).all(axis=2)
            & (uv[..., 0] >= -0.5)
            & (uv[..., 0] <= w - 0.5)
            & (uv[..., 1] >= -0.5)
            & (uv[..., 1] <= h - 0.5)
        )
        stray = seen & (rng.random((F, M)) < wrong)
        uv[stray] = rng.uniform((-0.5, -0.5), (w - 0.5, h - 0.5), (int(stray.sum()), 2))
        for f in range(F):
            out[f].append(rng.permutation(uv[f, seen[f]]))
    return out


def wand_capture(cameras: list[Camera], spec: WandSpec = WandSpec()) -> Capture:
    """The wand capture of ``spec`` seen by ``cameras``."""
    markers = wand_path(spec)
    return Capture(
        tuple(c.id for c in cameras),
        observe(cameras, markers, noise_px=spec.noise_px, wrong=spec.wrong, seed=spec.seed),
        markers,
    )


def lframe_capture(
    cameras: list[Camera], *, markers_mm=DEFAULT_LFRAME_MM, frames: int = 50, noise_px: float = 0.1, seed: int = 0
) -> Capture:
    """``frames`` frames of the static L-frame with markers at ``markers_mm`` (M, 3) in the GCS."""
    markers = np.broadcast_to(np.asarray(markers_mm, dtype=float), (frames, len(markers_mm), 3))
    return Capture(
        tuple(c.id for c in cameras), observe(cameras, markers, noise_px=noise_px, seed=seed + 1), markers.copy()
    )


@dataclasses.dataclass(frozen=True)
class WandScene:
    """The live world's wand calibration (``SimSpec.scene = "wand"``, the scenario's ``[wand]`` table): the L-frame
    (markers at ``lframe_mm`` (N, 3), GCS mm) lies on the floor for the first ``lframe_s`` of the session; then it is
    taken away and the wand (markers at ``offsets_mm`` along it) is waved through ``volume_mm`` (a box centred on the
    floor's origin, its middle at least ``floor_clearance_mm`` above the floor) along :class:`WandPath`, for as long
    as the session runs. Nobody's body is simulated: nothing hides a marker but the image's edges."""

    lframe_s: float = config.setting(5.0, ge=0)
    lframe_mm: tuple[tuple[float, float, float], ...] = DEFAULT_LFRAME_MM
    offsets_mm: tuple[float, ...] = DEFAULT_WAND_MM
    volume_mm: tuple[float, float, float] = config.setting(WandSpec.volume_mm, gt=0)
    floor_clearance_mm: float = config.setting(WandSpec.floor_clearance_mm, ge=0)


class LiveWand:
    """The markers of a :class:`WandScene` at any session time: the L-frame's N markers, then the wand's M, in that
    order (:attr:`names`); :meth:`shown` says which of them are in the volume at that time. The wand's path is that of
    :func:`wand_path` for the same geometry and ``seed``, from the moment the L-frame is taken away.
    ConfigError naming the key when the geometry is not an L-frame and a wand."""

    def __init__(self, scene: WandScene, *, seed: int = 0):
        try:
            Wand(scene.offsets_mm)
        except CalibrationError as e:
            raise ConfigError(f"sim: wand.offsets_mm: {e}") from e
        if len(scene.lframe_mm) < 3:
            raise ConfigError(
                f"sim: wand.lframe_mm: expected 3 or more markers [x, y, z] (mm), got {len(scene.lframe_mm)}"
            )
        self.scene = scene
        self.path = WandPath(
            WandSpec(
                offsets_mm=scene.offsets_mm,
                volume_mm=scene.volume_mm,
                floor_clearance_mm=scene.floor_clearance_mm,
                seed=seed,
            )
        )
        self.lframe_mm = np.array(scene.lframe_mm, dtype=float)
        n, m = len(scene.lframe_mm), len(scene.offsets_mm)
        self.names = tuple(f"lframe{i}" for i in range(n)) + tuple(f"wand{i}" for i in range(m))
        self._lframe = np.arange(n + m) < n

    def markers_at(self, t_s: float) -> np.ndarray:
        """(N + M, 3) mm: the L-frame's markers and the wand's at session time ``t_s`` (the wand's held at the start
        of its path while the L-frame lies there)."""
        wand = self.path.at(np.array([max(0.0, t_s - self.scene.lframe_s)]))[0]
        return np.vstack([self.lframe_mm, wand])

    def shown(self, t_s: float) -> np.ndarray:
        """(N + M,) bool: the markers in the volume at ``t_s``: the L-frame's before ``lframe_s``, the wand's after."""
        return self._lframe if t_s < self.scene.lframe_s else ~self._lframe
