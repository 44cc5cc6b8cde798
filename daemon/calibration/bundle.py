"""Bundle adjustment of a rig from wand samples: ``scipy.optimize.least_squares`` with a sparse Jacobian.

Unknowns: every camera's pose (Rodrigues vector, t mm; the ``fixed`` camera's pose is held, which fixes the world
frame), optionally its intrinsics (fx, fy, cx, cy px and the radial k1, k2 of OpenCV's model), and every wand
marker's position in every frame (mm). Residuals:

- reprojection: the observed centroid minus the marker's projection through the camera (``Camera.project``, the
  lens model included), px, two per observation;
- wand lengths: for every pair of markers of a frame, ``LENGTH_WEIGHT_PX_PER_MM · (|X_a − X_b| − d_ab)``, which fixes
  the scale (and the wand's straightness with three markers).

The loss is robust (``soft_l1`` with ``f_scale``), so that wrong detections that passed the labelling pull little.
The Jacobian's pattern (``jac_sparsity``: an observation depends on its camera and its marker, a length on two
markers) lets least_squares difference whole groups of columns at once and solve with LSMR. :func:`adjust` runs
twice: once from the given cameras, then, after dropping the observations above :data:`OUTLIER_SIGMAS` robust
standard deviations (the median residual distance / √(2 ln 2) per coordinate), once more with the scale of the
loss set to the noise.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import cv2
import numpy as np
import scipy.optimize
import scipy.sparse

from mocapd.daemon.core.errors import CalibrationError
from mocapd.daemon.rig.calfile import Calibration
from mocapd.daemon.rig.cameras import Camera
from mocapd.daemon.stages.reconstruct.triangulate import Triangulator

from .wand import WandSamples

log = logging.getLogger(__name__)

LENGTH_WEIGHT_PX_PER_MM = 1.0
"""A wand length residual of 1 mm weighs as much as a reprojection residual of this (px)."""
OUTLIER_SIGMAS = 5.0
"""Observations further than this many robust standard deviations from their projection are dropped."""
GATE_MEDIANS = 10.0
"""Before the first pass, observations further than this many times the median distance are dropped."""
MAX_NFEV = 100
"""Each pass stops after this many evaluations of the residuals (besides those of the Jacobian)."""
LSMR_TOLERANCES = {"atol": 1e-10, "btol": 1e-10}
"""LSMR's tolerances for each trust-region step: exact enough steps take fewer iterations (6 s, not 28, for
8 cameras × 2000 frames)."""
FIRST_SCALE_PX = 1.0
"""The robust loss's scale in the first pass, px (the starting poses may be a few px off)."""
UNUSABLE_PX = 1e6
"""The residual of a marker behind its camera, or of every observation for parameters that make no camera."""
INTRINSICS = ("fx", "fy", "cx", "cy", "k1", "k2")
"""The intrinsics refined with ``intrinsics=True``."""


@dataclasses.dataclass(frozen=True, eq=False)
class Adjustment:
    """The adjusted ``cameras``; ``points_mm`` (F, M, 3) the wand markers, NaN where not triangulated;
    ``residuals_px`` (F, C, M) the reprojection distance of every observation kept, NaN elsewhere;
    ``outliers`` (F, C, M) the observations dropped; ``sigma_px`` the robust noise estimate per coordinate
    (:func:`_sigma`);
    ``parameters`` and ``observations`` the problem's size; ``seconds`` its time."""

    cameras: list[Camera]
    points_mm: np.ndarray
    residuals_px: np.ndarray
    outliers: np.ndarray
    sigma_px: float
    parameters: int
    observations: int
    seconds: float

    def noise_floor_px(self, sigma_px: float) -> float:
        """The RMS reprojection distance that centroid noise of ``sigma_px`` per coordinate leaves after this fit:
        σ √2 √(1 − p/n), n the residual count and p the unknowns."""
        return sigma_px * np.sqrt(2 * (1 - self.parameters / (2 * self.observations)))

    @property
    def rms_px(self) -> float:
        """The RMS reprojection distance over the observations kept, px."""
        return float(np.sqrt(np.nanmean(self.residuals_px**2)))


class _Problem:
    """The least-squares problem of one pass (see the module docstring)."""

    def __init__(
        self,
        cameras: list[Camera],
        samples: WandSamples,
        points: np.ndarray,
        use: np.ndarray,
        fixed: int,
        intrinsics: bool,
    ):
        F, C, M = use.shape
        self.cameras, self.fixed, self.intrinsics = cameras, fixed, intrinsics
        self.n_point = F * M
        self.columns = []  # per camera: (extrinsic columns or None, intrinsic ones)
        n = 0
        for c in range(C):
            ext = None if c == fixed else np.arange(n, n + 6)
            n += 0 if c == fixed else 6
            intr = np.arange(n, n + len(INTRINSICS)) if intrinsics else None
            n += len(INTRINSICS) if intrinsics else 0
            self.columns.append((ext, intr))
        self.n_camera_params = n
        f, c, m = np.nonzero(use)
        self.obs_camera = c
        self.obs_point = f * M + m
        self.obs_uv = samples.uv[f, c, m]
        self.by_camera = [np.flatnonzero(c == k) for k in range(C)]
        a, b, d = samples.target.pairs
        placed = np.isfinite(points).all(axis=2)  # (F, M)
        frames, pair = np.nonzero(placed[:, a] & placed[:, b])
        self.len_a, self.len_b, self.len_d = frames * M + a[pair], frames * M + b[pair], d[pair]
        self.x0 = np.concatenate([self._pack(cameras), np.nan_to_num(points.reshape(-1))])

    def _pack(self, cameras: list[Camera]) -> np.ndarray:
        out = []
        for c, camera in enumerate(cameras):
            ext, intr = self.columns[c]
            if ext is not None:
                out += [cv2.Rodrigues(camera.R)[0].ravel(), camera.t_mm]
            if intr is not None:
                dist = np.zeros(5) if not len(camera.dist) else camera.dist
                out.append([camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2], dist[0], dist[1]])
        return np.concatenate(out) if out else np.zeros(0)

    def unpack(self, x: np.ndarray) -> tuple[list[Camera], np.ndarray]:
        cameras = []
        for c, camera in enumerate(self.cameras):
            ext, intr = self.columns[c]
            R, t = (camera.R, camera.t_mm) if ext is None else (cv2.Rodrigues(x[ext[:3]])[0], x[ext[3:]])
            K, dist = camera.K, camera.dist
            if intr is not None:
                fx, fy, cx, cy, k1, k2 = x[intr]
                K = np.array([[fx, camera.K[0, 1], cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
                dist = np.concatenate([[k1, k2], (camera.dist[2:] if len(camera.dist) else np.zeros(3))])
            cameras.append(dataclasses.replace(camera, K=K, R=R, t_mm=t, dist=dist))
        return cameras, x[self.n_camera_params :].reshape(-1, 3)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        try:
            cameras, X = self.unpack(x)
        except CalibrationError:  # a step to a focal length ≤ 0: far off, the trust region shrinks
            return np.full(2 * len(self.obs_uv) + len(self.len_d), UNUSABLE_PX)
        r = np.empty((len(self.obs_uv), 2))
        for camera, rows in zip(cameras, self.by_camera):
            r[rows] = camera.project(X[self.obs_point[rows]]) - self.obs_uv[rows]
        lengths = np.linalg.norm(X[self.len_a] - X[self.len_b], axis=1) - self.len_d
        return np.concatenate([np.nan_to_num(r.ravel(), nan=UNUSABLE_PX), LENGTH_WEIGHT_PX_PER_MM * lengths])

    def sparsity(self) -> scipy.sparse.csr_matrix:
        rows, cols = [], []
        n_obs = len(self.obs_uv)
        for k, (ext, intr) in enumerate(self.columns):
            own = np.concatenate([np.zeros(0, int)] + [c for c in (ext, intr) if c is not None])
            obs = self.by_camera[k]
            for axis in (0, 1):
                rows.append(np.repeat(2 * obs + axis, len(own)))
                cols.append(np.tile(own, len(obs)))
        point_cols = self.n_camera_params + 3 * self.obs_point[:, None] + np.arange(3)  # (n_obs, 3)
        for axis in (0, 1):
            rows.append(np.repeat(2 * np.arange(n_obs) + axis, 3))
            cols.append(point_cols.ravel())
        length_rows = 2 * n_obs + np.arange(len(self.len_d))
        for ends in (self.len_a, self.len_b):
            rows.append(np.repeat(length_rows, 3))
            cols.append((self.n_camera_params + 3 * ends[:, None] + np.arange(3)).ravel())
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        shape = (2 * n_obs + len(self.len_d), len(self.x0))
        return scipy.sparse.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=shape)


def reprojection(cameras: list[Camera], samples: WandSamples, points: np.ndarray) -> np.ndarray:
    """(F, C, M) px: the distance of every sample from the projection of its marker ``points`` (F, M, 3) mm."""
    F, M, _ = points.shape
    projected = np.stack([c.project(points.reshape(-1, 3)).reshape(F, M, 2) for c in cameras], axis=1)
    return np.linalg.norm(projected - samples.uv, axis=3)


def triangulate(
    cameras: list[Camera], samples: WandSamples, use: np.ndarray, *, gate_px: float = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """The wand markers (F, M, 3) mm triangulated from the observations ``use`` (F, C, M) of ``cameras``, and the
    observations used: while a marker's worst observation is further than ``gate_px`` from its projection, that
    observation is dropped and the marker triangulated again (NaN with fewer than two left)."""
    F, C, M = use.shape
    triangulator = Triangulator.from_calibration(Calibration(tuple(cameras)))
    use = use.copy()
    while True:
        uv = np.where(use[..., None], samples.uv, np.nan).transpose(1, 0, 2, 3).reshape(C, F * M, 2)
        points = triangulator.process(uv).points_mm.reshape(F, M, 3)
        error = np.where(use, reprojection(cameras, samples, points), -1.0)
        worst = np.argmax(error, axis=1)  # (F, M) camera
        bad = np.take_along_axis(error, worst[:, None], axis=1)[:, 0] > gate_px
        if not bad.any():
            return points, use & np.isfinite(points).all(axis=2)[:, None, :]
        f, m = np.nonzero(bad)
        use[f, worst[f, m], m] = False


def _pass(
    cameras: list[Camera],
    samples: WandSamples,
    use: np.ndarray,
    fixed: int,
    intrinsics: bool,
    *,
    gate_px: float,
    f_scale: float,
) -> tuple[list[Camera], np.ndarray, np.ndarray, int]:
    """One least-squares pass from ``cameras`` over the observations ``use`` (F, C, M) that survive ``gate_px``:
    the cameras, the residual distances (F, C, M) px (NaN where unused), the points (F, M, 3) mm and the number of
    unknowns."""
    points, use = triangulate(cameras, samples, use, gate_px=gate_px)
    problem = _Problem(cameras, samples, points, use, fixed, intrinsics)
    result = scipy.optimize.least_squares(
        problem.residuals,
        problem.x0,
        jac_sparsity=problem.sparsity(),
        loss="soft_l1",
        f_scale=f_scale,
        x_scale="jac",
        method="trf",
        tr_solver="lsmr",
        tr_options=LSMR_TOLERANCES,
        ftol=1e-8,
        xtol=1e-8,
        gtol=1e-10,
        max_nfev=MAX_NFEV,
    )
    log.debug("bundle pass: %s, %d evaluations, cost %.4g", result.message, result.nfev, result.cost)
    cameras, X = problem.unpack(result.x)
    residuals = np.full(use.shape, np.nan)
    residuals[use] = np.linalg.norm(result.fun[: 2 * len(problem.obs_uv)].reshape(-1, 2), axis=1)
    return cameras, residuals, X.reshape(points.shape), len(problem.x0)


def _sigma(residuals: np.ndarray, parameters: int) -> float:
    """The robust per-coordinate noise (px) of residual distances (NaN where unused) left by a fit of
    ``parameters`` unknowns: their median / √(2 ln 2), over √(1 − p/n)."""
    n = 2 * np.isfinite(residuals).sum()
    return float(np.nanmedian(residuals) / np.sqrt(2 * np.log(2)) / np.sqrt(max(1 - parameters / n, 1e-3)))


def adjust(cameras: list[Camera], samples: WandSamples, *, fixed: int, intrinsics: bool = False) -> Adjustment:
    """The bundle adjustment of ``cameras`` (the starting poses) to ``samples``, holding camera ``fixed`` (see the
    module docstring). CalibrationError when too few observations are left."""
    start = time.perf_counter()
    seen = samples.observed
    if seen.sum() < 10 * len(cameras):
        raise CalibrationError(
            f"bundle adjustment: only {int(seen.sum())} wand observations for {len(cameras)} cameras"
        )
    points, use = triangulate(cameras, samples, seen)
    gate = GATE_MEDIANS * float(np.nanmedian(np.where(use, reprojection(cameras, samples, points), np.nan)))
    cameras, residuals, _, parameters = _pass(
        cameras, samples, seen, fixed, intrinsics, gate_px=gate, f_scale=FIRST_SCALE_PX
    )
    sigma = _sigma(residuals, parameters)
    cameras, residuals, points, parameters = _pass(
        cameras, samples, seen, fixed, intrinsics, gate_px=OUTLIER_SIGMAS * sigma, f_scale=3 * sigma
    )
    sigma = _sigma(residuals, parameters)
    kept = np.isfinite(residuals)
    points[~kept.any(axis=1)] = np.nan
    log.info(
        "bundle adjustment: %d observations (%d dropped as outliers), σ %.3f px, %.1f s",
        kept.sum(),
        (seen & ~kept).sum(),
        sigma,
        time.perf_counter() - start,
    )
    return Adjustment(
        cameras, points, residuals, seen & ~kept, sigma, parameters, int(kept.sum()), time.perf_counter() - start
    )
