"""Centroid accuracy of marker detection on simulated frames: RMS error (px) against the true spot centres, as a
table of marker diameter and read noise (shot noise on), 40 isolated markers × 10 frames per cell.

    .venv/bin/python bench/detect_accuracy.py"""

import numpy as np
from scipy.spatial import cKDTree

from mocapd.daemon.stages.detect import Detector
from mocapd.sim.render import SpotRenderer

DIAMETERS_PX = (4, 6, 8, 10, 12, 15)
READ_NOISE_DN = (0.0, 1.5, 3.0)  # none, the simulator's default, twice it


def rms_px(diameter: float, read_noise: float, frames: int = 10) -> float:
    renderer = SpotRenderer(
        (1280, 1024), read_noise_dn=read_noise, shot_noise=0.3 if read_noise else 0.0, seed=int(diameter)
    )
    detector, errors = Detector(), []
    for k in range(frames):
        rng = np.random.default_rng(k)
        grid = np.stack(np.meshgrid(np.linspace(60, 1220, 8), np.linspace(80, 940, 5)), -1).reshape(-1, 2)
        truth = grid + rng.uniform(-10, 10, grid.shape)
        image = renderer.render(
            truth, np.full(len(truth), float(diameter)), rng.uniform(120, 230, len(truth)), noise=read_noise > 0
        )
        errors.append(cKDTree(detector.blobs(image)[0]).query(truth)[0])
    return float(np.sqrt(np.mean(np.concatenate(errors) ** 2)))


def main() -> None:
    print("centroid RMS error (px; target <= 0.05) by marker diameter (columns, px) and read noise (rows, DN)")
    print("noise \\ diameter " + "".join(f"{d:>8d}" for d in DIAMETERS_PX))
    for noise in READ_NOISE_DN:
        print(f"{noise:>16.1f} " + "".join(f"{rms_px(d, noise):8.4f}" for d in DIAMETERS_PX))


if __name__ == "__main__":
    main()
