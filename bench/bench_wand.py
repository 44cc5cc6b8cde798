"""Wand calibration speed: 8 cameras × 2000 wand frames from nothing to a bundle-adjusted calibration.

    .venv/bin/python bench/bench_wand.py [--runs 3]

The sim's default rig (8 cameras of 1280×1024 px), a 3-marker 500 mm wand waved for 2000 frames, centroid noise
0.1 px, no extrinsics given. Each run labels the samples, initialises (pairwise essential matrices chained over the
camera graph) and bundle-adjusts (two passes); the line printed gives the medians over the runs of the total and of
each part, on one BLAS thread (the machine is shared: read the split as well as the total). Target (issue 9): ≤ 30 s.
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from mocapd.daemon.calibration import wandcal  # noqa: E402
from mocapd.daemon.calibration.wand import Wand, label  # noqa: E402
from mocapd.sim import rig  # noqa: E402
from mocapd.sim import wand as simwand  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    args = p.parse_args()
    cameras = rig.build(rig.RigSpec())
    spec = simwand.WandSpec(frames=2000, noise_px=0.1)
    capture = simwand.wand_capture(cameras, spec)
    blind = [dataclasses.replace(c, R=np.eye(3), t_mm=np.zeros(3)) for c in cameras]
    parts = []
    for _ in range(args.runs):
        start = time.perf_counter()
        samples = label(Wand(spec.offsets_mm), blind, np.arange(spec.frames), capture.centroids)
        labelled = time.perf_counter() - start
        result = wandcal.calibrate(blind, samples)
        parts.append((time.perf_counter() - start, labelled, result.init_s, result.bundle_s))
    total, labelled, init, bundle = np.median(parts, axis=0)
    a = result.adjustment
    print(
        f"wand calibration, 8 cameras × 2000 frames: {total:.1f} s from nothing (median of {args.runs}; target "
        f"≤ 30 s): labelling {labelled:.2f} s, initialisation {init:.2f} s ({100 * init / total:.0f} %), bundle "
        f"adjustment {bundle:.1f} s ({100 * bundle / total:.0f} %, {a.parameters} unknowns, {a.observations} "
        f"observations); RMS {a.rms_px:.3f} px = {a.rms_px / a.noise_floor_px(spec.noise_px):.3f} × the noise floor"
    )


if __name__ == "__main__":
    main()
