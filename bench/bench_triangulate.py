"""Triangulation speed and accuracy on one core, against baselines measured in the same run: a per-point SVD loop
(the common way, as aniposelib's ``triangulate_simple``), per-point ``scipy.optimize.least_squares`` (the
maximum-likelihood reference) and OpenCV's two-view ``cv2.triangulatePoints``.

    .venv/bin/python bench/bench_triangulate.py

The rig is the simulator's default (8 cameras of 1280×1024 px around a 4 × 3 × 2 m volume); points are uniform in
the volume, their ideal projections get 0.3 px of Gaussian noise. Each time is the median of several runs; the
machine is shared, so read the ratios. Targets (issue 3): 100 000 points × 8 cameras, linear, ≥ 20× faster than the
per-point loop with the same result to 1e-9 relative; a 40-marker × 8-camera frame set, linear and refined, < 200 µs.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from mocapd.daemon.stages.reconstruct.triangulate import Triangulator  # noqa: E402
from mocapd.sim.rig import RigSpec, load_rig  # noqa: E402

NOISE_PX = 0.3


def timed(fn, runs: int, calls: int = 1):
    """The median seconds per call of ``fn`` over ``runs`` runs of ``calls`` calls, and what its last call returned."""
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        for _ in range(calls):
            result = fn()
        times.append((time.perf_counter() - start) / calls)
    return float(np.median(times)), result


def scene(P: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` points uniform in the default volume and their noisy ideal projections (C, n, 2)."""
    half = np.array(RigSpec().volume_mm) / 2
    xyz = rng.uniform([-half[0], -half[1], 0.0], [half[0], half[1], 2 * half[2]], (n, 3))
    h = np.einsum("cij,nj->cni", P, np.column_stack([xyz, np.ones(n)]))
    return xyz, h[..., :2] / h[..., 2:] + rng.normal(0, NOISE_PX, (len(P), n, 2))


def svd_loop(points2d: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Per point: the DLT rows of the cameras that see it, stacked, and the last right singular vector."""
    out = np.full((points2d.shape[1], 3), np.nan)
    for n in range(points2d.shape[1]):
        seen = np.isfinite(points2d[:, n, 0])
        if seen.sum() < 2:
            continue
        rows = (points2d[seen, n, :, None] * P[seen, 2, None, :] - P[seen, :2]).reshape(-1, 4)
        x = np.linalg.svd(rows)[2][-1]
        out[n] = x[:3] / x[3]
    return out


def least_squares_loop(points2d: np.ndarray, P: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per point: scipy's least squares on the reprojection error, from ``start`` (N, 3)."""
    out = np.full_like(start, np.nan)
    for n in range(points2d.shape[1]):
        seen = np.isfinite(points2d[:, n, 0])
        Ps, uv = P[seen], points2d[seen, n]

        def residuals(x: np.ndarray) -> np.ndarray:
            h = Ps[:, :, :3] @ x + Ps[:, :, 3]
            return (h[:, :2] / h[:, 2:] - uv).ravel()

        out[n] = scipy.optimize.least_squares(residuals, start[n], method="lm", xtol=1e-12, ftol=1e-12).x
    return out


def exact_linear(points2d: np.ndarray, P: np.ndarray) -> np.ndarray:
    """The homogeneous DLT solution in 80-bit long double (x86): B = AᵀA summed per camera, then Newton on the
    secular equation with Cramer's rule, all in long double. A reference for both float64 methods."""
    ld = np.longdouble
    u, v = points2d[..., 0].astype(ld), points2d[..., 1].astype(ld)
    rows = np.concatenate(
        [
            u[..., None] * P[:, None, 2].astype(ld) - P[:, None, 0].astype(ld),
            v[..., None] * P[:, None, 2].astype(ld) - P[:, None, 1].astype(ld),
        ]
    )  # (2C, N, 4)
    B = np.einsum("kni,knj->nij", rows, rows)
    M, m, beta = B[:, :3, :3], B[:, :3, 3], B[:, 3, 3]

    def solve(A: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Cramer's rule for symmetric A (N, 3, 3): the rows of the adjugate are cross products of A's rows."""
        cof = np.stack([np.cross(A[:, 1], A[:, 2]), np.cross(A[:, 2], A[:, 0]), np.cross(A[:, 0], A[:, 1])], 1)
        return np.einsum("nij,nj->ni", cof, r) / np.einsum("ni,ni->n", A[:, 0], cof[:, 0])[:, None]

    lam = np.zeros(len(M), dtype=ld)
    for _ in range(6):
        X = solve(M - lam[:, None, None] * np.eye(3, dtype=ld), -m)
        lam = lam + (beta - lam + np.einsum("ni,ni->n", m, X)) / (1 + np.einsum("ni,ni->n", X, X))
    return solve(M - lam[:, None, None] * np.eye(3, dtype=ld), -m)


def relative(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.nanmax(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)))


def main() -> None:
    cpu = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {cpu})
    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    P = np.stack([c.P for c in load_rig()])
    linear, refined = Triangulator(P, refine=False), Triangulator(P)
    print(f"one core (cpu {cpu}); the simulator's default rig, {len(P)} cameras; {NOISE_PX} px of noise")

    _, frame = scene(P, 40, rng)
    t_linear, ours = timed(lambda: linear.process(frame), 15, 200)
    t_refined, ours_refined = timed(lambda: refined.process(frame), 15, 200)
    t_loop, loop = timed(lambda: svd_loop(frame, P), 7, 10)
    t_ls, reference = timed(lambda: least_squares_loop(frame, P, loop), 5)
    print(
        f"frame set 40 markers x 8 cameras, linear: batched {t_linear * 1e6:.1f} us, per-point SVD loop "
        f"{t_loop * 1e6:.0f} us ({t_loop / t_linear:.1f}x); max relative difference "
        f"{relative(ours.points_mm, loop):.1e}"
    )
    print(
        f"frame set 40 markers x 8 cameras, linear + refinement: batched {t_refined * 1e6:.1f} us "
        f"(target < 200 us), per-point SVD loop + least_squares {t_ls * 1e3:.1f} ms ({t_ls / t_refined:.0f}x); "
        f"max difference {np.abs(ours_refined.points_mm - reference).max():.1e} mm"
    )

    _, recording = scene(P, 100_000, rng)
    t_linear, ours = timed(lambda: linear.process(recording), 5)
    t_refined, _ = timed(lambda: refined.process(recording), 5)
    t_loop, loop = timed(lambda: svd_loop(recording, P), 3)
    print(
        f"recording 100000 points x 8 cameras, linear: batched {t_linear * 1e3:.1f} ms, per-point SVD loop "
        f"{t_loop:.2f} s ({t_loop / t_linear:.0f}x faster, target >= 20x); max relative difference "
        f"{relative(ours.points_mm, loop):.1e} (target <= 1e-9)"
    )
    print(
        f"recording 100000 points x 8 cameras, linear + refinement: batched {t_refined * 1e3:.1f} ms "
        f"({t_refined / 1e5 * 1e9:.0f} ns a point)"
    )

    for n, runs, calls, unit, scale in ((40, 15, 200, "us", 1e6), (100_000, 5, 1, "ms", 1e3)):
        pair = recording[:2, :n]
        two = Triangulator(P[:2], refine=False)
        a, b = pair[0].T.copy(), pair[1].T.copy()

        def opencv() -> np.ndarray:
            X = cv2.triangulatePoints(P[0], P[1], a, b)
            return (X[:3] / X[3]).T

        (t_ours, ours), (t_cv, theirs) = timed(lambda: two.process(pair), runs, calls), timed(opencv, runs, calls)
        print(
            f"two views, {n} points, linear: batched {t_ours * scale:.1f} {unit}, cv2.triangulatePoints "
            f"{t_cv * scale:.1f} {unit} ({t_cv / t_ours:.2f}x); max relative difference "
            f"{relative(ours.points_mm, theirs):.1e}"
        )

    for unseen in (0.0, 0.3):
        xyz, points2d = scene(P, 2000, np.random.default_rng(1))
        points2d[np.random.default_rng(2).random(points2d.shape[:2]) < unseen] = np.nan
        lin, ref = linear.process(points2d), refined.process(points2d)
        ok = lin.n_cameras >= 2
        reference = least_squares_loop(points2d[:, ok], P, lin.points_mm[ok])
        rms = {
            name: float(np.sqrt(np.mean(np.sum((x - xyz[ok]) ** 2, axis=1))))
            for name, x in (("linear", lin.points_mm[ok]), ("refined", ref.points_mm[ok]), ("least_squares", reference))
        }
        print(
            f"accuracy, 2000 points, {100 * unseen:.0f} % of views unseen: RMS 3-D error linear "
            f"{rms['linear']:.4f} mm, refined {rms['refined']:.4f} mm, per-point least_squares "
            f"{rms['least_squares']:.4f} mm (refined/least_squares {rms['refined'] / rms['least_squares']:.4f}, "
            f"target within 2 %); the linear estimate's excess "
            f"{100 * (rms['linear'] / rms['least_squares'] - 1):.1f} %"
        )
    full = recording[:, :2000]
    exact = exact_linear(full, P).astype(float)
    print(
        f"accuracy of the linear solution against an 80-bit reference, 2000 points x 8 cameras: batched "
        f"{relative(linear.process(full).points_mm, exact):.1e}, per-point SVD loop "
        f"{relative(svd_loop(full, P), exact):.1e} relative"
    )


if __name__ == "__main__":
    main()
