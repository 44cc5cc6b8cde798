"""The direct linear transformation (DLT) of Abdel-Aziz & Karara (1971) and the lens terms of Marzan & Karara (1975).

A camera maps a world point (X, Y, Z) (mm in mocapd; any length unit here) to the image point (u, v) (px)::

    u = (L1 X + L2 Y + L3 Z + L4) / (L9 X + L10 Y + L11 Z + 1)
    v = (L5 X + L6 Y + L7 Z + L8) / (L9 X + L10 Y + L11 Z + 1)

The eleven coefficients, written as ``[[L1 L2 L3 L4], [L5 L6 L7 L8], [L9 L10 L11 1]]``, are the 3×4 camera matrix of
projective geometry scaled so that its last element is 1 (:func:`to_matrix`, :func:`from_matrix`; K, R, t are in
:mod:`.cameras`). Six or more control points that are not coplanar determine them. Two estimators are provided, because
the published tools use both:

- ``"normalized"`` (the default): the homogeneous form solved by SVD after a similarity normalisation of both point sets
  (Hartley's conditioning), as BMC's ``DLT.py`` (Duarte) and dltx compute it. The normalisation moves each point set's
  centroid to the origin and divides by one isotropic scale, the standard deviation of all its coordinates taken
  together (``np.std`` of the array, as BMC does). The algebraic minimiser depends on that scale: this one reproduces
  BMC's published coefficients to their nine printed digits, Hartley's mean-distance scale moves them by up to 0.4 %.
- ``"classic"``: Abdel-Aziz & Karara's least squares with the twelfth element fixed to 1, on the raw coordinates, as
  vaila computes it.

The extended DLT (:func:`calibrate_extended`) adds Marzan & Karara's lens terms L12–L16, which correct the observed
image point before the linear model, in the form Kwon3D documents. With ξ = u − u0, η = v − v0, r² = ξ² + η² about the
principal point (u0, v0) of the DLT (:func:`principal_point`)::

    Δu = ξ (L12 r² + L13 r⁴ + L14 r⁶) + L15 (r² + 2ξ²) + L16 ξη
    Δv = η (L12 r² + L13 r⁴ + L14 r⁶) + L15 ξη + L16 (r² + 2η²)

and (u + Δu, v + Δv) follows the 11-parameter model. L12–L14 are the radial terms (px⁻², px⁻⁴, px⁻⁶), L15–L16 the
decentring terms (px⁻¹). The "12-parameter" DLT uses L12 only, the "14-parameter" DLT L12, L15 and L16, the
"16-parameter" DLT all five. They are solved iteratively (Levenberg–Marquardt) from the linear solution, on the
residuals in pixels. :func:`compare_lens` says whether the terms help: an F-test of the residuals against the same
least squares without them.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Literal

import numpy as np
import scipy.optimize
import scipy.stats

from mocapd.daemon.core.errors import CalibrationError

log = logging.getLogger(__name__)

Method = Literal["normalized", "classic"]
METHODS: tuple[Method, ...] = ("normalized", "classic")
MIN_POINTS = 6
"""Control points the 11-parameter DLT needs at least."""
MIN_THICKNESS = 1e-3
"""Control points whose spread out of their best-fitting plane (or line) is below this fraction of their largest
spread are coplanar (collinear) for the DLT: it cannot be solved from them."""
LENS_TERMS: dict[int, tuple[int, ...]] = {11: (), 12: (0,), 14: (0, 3, 4), 16: (0, 1, 2, 3, 4)}
"""The lens terms (indices into L12..L16) of the 11-, 12-, 14- and 16-parameter DLT."""
LENS_SIGNIFICANCE = 0.05
"""The lens terms "help" when the F-test rejects "they do not" at this level."""


@dataclasses.dataclass(frozen=True, eq=False)
class DLTFit:
    """One camera's DLT, fitted to control points.

    ``L``: (11,) L1..L11. ``lens``: (5,) L12..L16 (px⁻², px⁻⁴, px⁻⁶, px⁻¹, px⁻¹), None for the 11-parameter DLT.
    ``residuals_px``: (N,) px, for each control point the distance between its observed image point (lens-corrected
    when there are lens terms) and its projection. ``method``: ``normalized``, ``classic`` or ``extended-P`` with P the
    number of parameters. ``evaluations``: residual evaluations of the extended solution (0 for the linear ones).
    """

    L: np.ndarray
    residuals_px: np.ndarray
    method: str
    lens: np.ndarray | None = None
    n_parameters: int = 11
    """11, plus the lens terms fitted."""
    evaluations: int = 0

    @property
    def rms_px(self) -> float:
        """The RMS of the per-point residuals, px."""
        return float(np.sqrt(np.mean(self.residuals_px**2)))

    @property
    def ssr_px2(self) -> float:
        """The sum of squared residuals over both image coordinates, px²."""
        return float(np.sum(self.residuals_px**2))


def to_matrix(L: np.ndarray) -> np.ndarray:
    """The 3×4 camera matrix ``[[L1 L2 L3 L4], [L5 L6 L7 L8], [L9 L10 L11 1]]`` of the DLT coefficients ``L`` (11,)."""
    L = np.asarray(L, dtype=float)
    if L.shape != (11,):
        raise CalibrationError(f"DLT: expected 11 coefficients, got an array of shape {L.shape}")
    return np.append(L, 1.0).reshape(3, 4)


def from_matrix(P: np.ndarray) -> np.ndarray:
    """The 11 DLT coefficients of the camera matrix ``P`` (3, 4): ``P`` scaled so that ``P[2, 3]`` is 1.

    Raises CalibrationError when ``P[2, 3]`` is 0 (relative to P), that is when the world origin lies in the camera's
    principal plane (the plane through its centre, parallel to the image): the DLT's L12 = 1 cannot represent that."""
    P = np.asarray(P, dtype=float)
    if not abs(P[2, 3]) > 1e-12 * np.abs(P[2, :3]).max():
        raise CalibrationError(
            "the world origin lies in the camera's principal plane (its depth is 0), which the "
            "11-parameter DLT (L12 = 1) cannot represent: put the origin in front of the camera"
        )
    return (P / P[2, 3]).ravel()[:11]


def project(L: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    """Image points (N, 2) px of the world points ``xyz`` (N, 3) through the DLT coefficients ``L`` (11,)."""
    P = to_matrix(L)
    h = np.asarray(xyz, dtype=float) @ P[:, :3].T + P[:, 3]
    return h[:, :2] / h[:, 2:]


def principal_point(L: np.ndarray) -> np.ndarray:
    """The principal point (u0, v0) px of the DLT coefficients ``L`` (11,): where the optical axis meets the image."""
    L = np.asarray(L, dtype=float)
    axis = L[8:11]
    return np.array([L[0:3] @ axis, L[4:7] @ axis]) / (axis @ axis)


def lens_offset(uv: np.ndarray, principal_point_px: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Marzan & Karara's correction (Δu, Δv) (N, 2) px at the observed image points ``uv`` (N, 2) px, for the lens
    terms ``lens`` = L12..L16 (5,) about ``principal_point_px`` (2,). The ideal image point is ``uv + offset``."""
    xi, eta = (np.asarray(uv, dtype=float) - principal_point_px).T
    r2 = xi * xi + eta * eta
    radial = r2 * (lens[0] + r2 * (lens[1] + r2 * lens[2]))
    return np.stack(
        [
            xi * radial + lens[3] * (r2 + 2 * xi * xi) + lens[4] * xi * eta,
            eta * radial + lens[3] * xi * eta + lens[4] * (r2 + 2 * eta * eta),
        ],
        axis=-1,
    )


def apply_lens(
    uv_ideal: np.ndarray,
    principal_point_px: np.ndarray,
    lens: np.ndarray,
    *,
    tol_px: float = 1e-9,
    max_iterations: int = 100,
) -> np.ndarray:
    """The observed image points (N, 2) px whose Marzan & Karara correction gives ``uv_ideal`` (N, 2) px: the inverse
    of :func:`lens_offset`, by fixed-point iteration. Points where it does not converge to ``tol_px`` are NaN."""
    uv_ideal = np.asarray(uv_ideal, dtype=float)
    uv = uv_ideal.copy()
    for _ in range(max_iterations):
        step = uv_ideal - lens_offset(uv, principal_point_px, lens) - uv
        uv += step
        if not np.nanmax(np.abs(step), initial=0.0) > tol_px:
            return uv
    uv[~(np.abs(step) <= tol_px).all(axis=1)] = np.nan
    return uv


def check_control(xyz: np.ndarray, uv: np.ndarray, *, min_points: int = MIN_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``xyz`` (N, 3) and ``uv`` (N, 2) as float arrays, or CalibrationError saying why they cannot calibrate a
    camera: wrong shapes, different lengths, NaN, fewer than ``min_points``, coincident, collinear or coplanar control
    points, coincident image points. (Collinear image points are found when solving: the equations are degenerate.)"""
    try:
        xyz = np.asarray(xyz, dtype=float)
        uv = np.asarray(uv, dtype=float)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"control points: expected numbers ({e})") from e
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise CalibrationError(f"control points: expected an (N, 3) array of X, Y, Z, got shape {xyz.shape}")
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise CalibrationError(f"image points: expected an (N, 2) array of u, v, got shape {uv.shape}")
    if len(xyz) != len(uv):
        raise CalibrationError(f"{len(xyz)} control points but {len(uv)} image points: the lengths differ")
    bad = ~(np.isfinite(xyz).all(axis=1) & np.isfinite(uv).all(axis=1))
    if bad.any():
        raise CalibrationError(
            f"control points {np.flatnonzero(bad).tolist()} have NaN or infinite coordinates (leave unseen points out)"
        )
    if len(xyz) < min_points:
        raise CalibrationError(f"needs at least {min_points} control points, got {len(xyz)}")
    spread = np.linalg.svd(xyz - xyz.mean(axis=0), compute_uv=False)
    if spread[0] == 0:
        raise CalibrationError("the control points all coincide")
    if spread[1] <= MIN_THICKNESS * spread[0]:
        raise CalibrationError("the control points are collinear: the DLT needs points spread in 3-D")
    if spread[2] <= MIN_THICKNESS * spread[0]:
        raise CalibrationError(
            f"the control points are coplanar (their spread off the best-fitting plane is "
            f"{spread[2] / spread[0]:.1e} of their extent): the DLT needs points off one plane"
        )
    if np.all(uv == uv[0]):
        raise CalibrationError("the image points all coincide")
    return xyz, uv


def _design(xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The homogeneous DLT equations (2N, 12): row 2i is (u_i P3 − P1)·X̃_i = 0 with its sign flipped, 2i+1 for v."""
    n = len(xyz)
    A = np.zeros((2 * n, 12))
    for row, coord in ((0, 0), (1, 1)):
        block = A[row::2]
        block[:, 4 * row : 4 * row + 3] = xyz
        block[:, 4 * row + 3] = 1.0
        block[:, 8:11] = -uv[:, coord, None] * xyz
        block[:, 11] = -uv[:, coord]
    return A


def _similarity(x: np.ndarray) -> np.ndarray:
    """The normalising similarity (d+1, d+1) of the points ``x`` (N, d): centroid to 0, scale 1/std (see above)."""
    d = x.shape[1]
    scale = np.std(x)
    T = np.eye(d + 1)
    T[:d, :d] /= scale
    T[:d, d] = -x.mean(axis=0) / scale
    return T


def _residuals(L: np.ndarray, xyz: np.ndarray, uv: np.ndarray) -> np.ndarray:
    return np.linalg.norm(project(L, xyz) - uv, axis=1)


_UNDETERMINED = (
    "the image points do not determine the camera (the equations are degenerate: are the image points "
    "collinear or coincident?)"
)


def _lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares with column equilibration; CalibrationError when the columns are (nearly) dependent."""
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    x, _, _, s = np.linalg.lstsq(A / scale, b, rcond=None)
    if not s[-1] > 1e-12 * s[0]:
        raise CalibrationError(_UNDETERMINED)
    return x / scale


def calibrate(xyz: np.ndarray, uv: np.ndarray, method: Method = "normalized") -> DLTFit:
    """The 11-parameter DLT of one camera from control points ``xyz`` (N, 3) and their image points ``uv`` (N, 2) px.

    ``method`` is ``"normalized"`` (homogeneous SVD, BMC) or ``"classic"`` (L12 = 1 least squares, vaila); see the
    module docstring. Raises CalibrationError on degenerate input (:func:`check_control`)."""
    xyz, uv = check_control(xyz, uv)
    if method == "normalized":
        Tx, Tu = _similarity(xyz), _similarity(uv)
        A = _design(xyz @ Tx[:3, :3].T + Tx[:3, 3], uv @ Tu[:2, :2].T + Tu[:2, 2])
        _, s, Vt = np.linalg.svd(A)
        if not s[-2] > 1e-10 * s[0]:
            raise CalibrationError(_UNDETERMINED)
        L = from_matrix(np.linalg.inv(Tu) @ Vt[-1].reshape(3, 4) @ Tx)
    elif method == "classic":
        A = _design(xyz, uv)
        L = _lstsq(A[:, :11], -A[:, 11])
    else:
        raise CalibrationError(f"unknown DLT method {method!r} (expected one of {', '.join(METHODS)})")
    return DLTFit(L=L, residuals_px=_residuals(L, xyz, uv), method=method)


_LENS_POWERS = np.array([2, 4, 6, 1, 1])
"""The power of a pixel length in each lens term's unit (L12 is px⁻², L15 px⁻¹...)."""


def calibrate_extended(xyz: np.ndarray, uv: np.ndarray, parameters: int = 16, *, start: DLTFit | None = None) -> DLTFit:
    """The DLT with Marzan & Karara's lens terms: ``parameters`` is 12, 14 or 16 (11 gives the same least squares
    without lens terms, the baseline :func:`compare_lens` tests against). ``xyz`` (N, 3), ``uv`` (N, 2) px as for
    :func:`calibrate`; it needs more equations than parameters, ``N > parameters / 2``.

    Levenberg–Marquardt on the pixel residuals (lens-corrected observed point minus projection), from ``start``
    (default: the normalised 11-parameter DLT) with the lens terms at 0. The lens terms are solved in image
    coordinates divided by the image points' RMS radius, so that all unknowns are of order 1."""
    if parameters not in LENS_TERMS:
        raise CalibrationError(f"the extended DLT has 11, 12, 14 or 16 parameters, not {parameters}")
    terms = list(LENS_TERMS[parameters])
    xyz, uv = check_control(xyz, uv, min_points=max(MIN_POINTS, parameters // 2 + 1))
    L0 = (start if start is not None else calibrate(xyz, uv)).L
    scale = float(np.sqrt(np.mean(np.sum((uv - uv.mean(axis=0)) ** 2, axis=1))))
    units = scale ** _LENS_POWERS[terms]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lens = np.zeros(5)
        lens[terms] = x[11:] / units
        return x[:11], lens

    def residuals(x: np.ndarray) -> np.ndarray:
        L, lens = unpack(x)
        return (uv + lens_offset(uv, principal_point(L), lens) - project(L, xyz)).ravel()

    solution = scipy.optimize.least_squares(
        residuals, np.append(L0, np.zeros(len(terms))), method="lm", x_scale="jac", ftol=1e-14, xtol=1e-14, gtol=1e-14
    )
    if solution.status <= 0 or not np.all(np.isfinite(solution.x)):
        raise CalibrationError(f"the {parameters}-parameter DLT did not converge: {solution.message}")
    L, lens = unpack(solution.x)
    return DLTFit(
        L=L,
        residuals_px=np.linalg.norm(residuals(solution.x).reshape(-1, 2), axis=1),
        method=f"extended-{parameters}",
        lens=lens if terms else None,
        n_parameters=parameters,
        evaluations=int(solution.nfev),
    )


@dataclasses.dataclass(frozen=True)
class LensComparison:
    """Whether lens terms help: ``extended`` against ``base``, the same least squares without lens terms, by an F-test
    of the residuals (nested models). ``sigma_px`` is the residual standard error per image coordinate,
    √(SSR / (2N − p)), with p the number of parameters."""

    base: DLTFit
    extended: DLTFit
    f_statistic: float
    p_value: float

    @property
    def helps(self) -> bool:
        return self.p_value < LENS_SIGNIFICANCE

    @staticmethod
    def sigma_px(fit: DLTFit) -> float:
        return float(np.sqrt(fit.ssr_px2 / (2 * len(fit.residuals_px) - fit.n_parameters)))

    def describe(self) -> str:
        e, b = self.extended, self.base
        verdict = "help" if self.helps else "do not help"
        return (
            f"{e.n_parameters}-parameter DLT: RMS {e.rms_px:.3f} px (σ {self.sigma_px(e):.3f} px per coordinate) "
            f"against {b.rms_px:.3f} px (σ {self.sigma_px(b):.3f} px) without lens terms: the lens terms {verdict} "
            f"(F = {self.f_statistic:.3g}, p = {self.p_value:.2g})"
        )


def compare_lens(
    xyz: np.ndarray, uv: np.ndarray, parameters: int = 16, *, start: DLTFit | None = None
) -> LensComparison:
    """Fit the ``parameters``-parameter DLT (12, 14 or 16) and the same least squares without lens terms, and test
    whether the lens terms reduce the residuals more than their number of parameters explains."""
    if parameters == 11:
        raise CalibrationError("compare_lens: 11 parameters have no lens terms to compare")
    base = calibrate_extended(xyz, uv, 11, start=start)
    extended = calibrate_extended(xyz, uv, parameters, start=start)
    dof = 2 * len(extended.residuals_px) - extended.n_parameters
    extra = extended.n_parameters - base.n_parameters
    gain = max(base.ssr_px2 - extended.ssr_px2, 0.0)
    f = np.inf if extended.ssr_px2 == 0 else (gain / extra) / (extended.ssr_px2 / dof)
    p = float(scipy.stats.f.sf(f, extra, dof)) if extra > 0 else 1.0
    return LensComparison(base=base, extended=extended, f_statistic=float(f), p_value=p)
