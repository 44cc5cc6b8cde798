"""Marker detection speed on a 1280×1024 frame with 40 markers (4–15 px), against a plain copy of the same frame
(the floor: every pixel read once) and OpenCV's SimpleBlobDetector set up to find the same blobs, all measured in
the same run.

    .venv/bin/python bench/bench_detect.py

Each time is the median of 9 runs of 100 calls; the machine is shared, so read the ratios. Then where the time
goes, each part timed alone on the same frame: the one call in C (``Detector.detect``: the pass over the pixels, the
classification of the blobs and the split of merged ones, all without the interpreter lock) and the Python that
remains around it, wrapping its result as numpy arrays (``centroid_views``). Last, frames detected per second by 1,
2 and 8 threads at once, each with its own detector (the call lets the interpreter lock go, so threads detect in
parallel; the machine has 2 cores)."""

import threading
import time

import cv2
import numpy as np
from timing import median_s

from mocapd.daemon.stages.detect import Detector, centroid_views
from mocapd.sim.render import SpotRenderer

RUNS, CALLS = 9, 100


def frame_with_40_markers() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    grid = np.stack(np.meshgrid(np.linspace(70, 1210, 8), np.linspace(90, 930, 5)), axis=-1).reshape(-1, 2)
    centres = grid + rng.uniform(-20, 20, grid.shape)
    image = SpotRenderer((1280, 1024)).render(centres, rng.uniform(4, 15, 40), rng.uniform(120, 230, 40))
    return image, centres


def blob_detector(threshold_dn: int) -> cv2.SimpleBlobDetector:
    """SimpleBlobDetector for bright round blobs of 4–15 px, with its default threshold sweep above our threshold."""
    p = cv2.SimpleBlobDetector_Params()
    p.blobColor = 255
    p.minThreshold, p.maxThreshold, p.thresholdStep = threshold_dn, 220, 10
    p.minArea, p.maxArea = 6, 400
    p.filterByCircularity = p.filterByConvexity = p.filterByInertia = False
    return cv2.SimpleBlobDetector_create(p)


def main() -> None:
    image, centres = frame_with_40_markers()
    detector = Detector()
    found = detector.blobs(image)[0]
    sbd = blob_detector(detector.settings.threshold_dn)
    assert len(found) == 40 and len(sbd.detect(image)) == 40, "both must find the 40 markers"
    copy_s = median_s(image.copy, runs=RUNS, calls=CALLS)
    ours_s = median_s(lambda: detector.blobs(image), runs=RUNS, calls=CALLS)
    sbd_s = median_s(lambda: sbd.detect(image), runs=RUNS, calls=CALLS)
    print(
        f"detect 40 markers in 1280x1024: {ours_s * 1e3:.3f} ms = {ours_s / copy_s:.1f}x a plain copy "
        f"({copy_s * 1e3:.3f} ms; target <= 3x) and {sbd_s / ours_s:.1f}x faster than SimpleBlobDetector "
        f"({sbd_s * 1e3:.2f} ms; target >= 15x)"
    )
    print(" | ".join(f"{name} {t * 1e3:.3f} ms = {t / copy_s:.2f}x" for name, t in stages(detector, image).items()))
    print("frames/s detected by threads at once: " + ", ".join(f"{n}: {frames_per_s(image, n):.0f}" for n in (1, 2, 8)))


def stages(detector: Detector, image: np.ndarray) -> dict[str, float]:
    """Seconds per call of each part of ``detector.blobs(image)``."""
    found = detector.detect(image)
    steps = {
        "detect (C, without the lock: pass, classification, splits)": lambda: detector.detect(image),
        "views (numpy, its result wrapped as 5 arrays)": lambda: centroid_views(found),
    }
    return {name: median_s(fn, runs=RUNS, calls=CALLS) for name, fn in steps.items()}


def frames_per_s(image: np.ndarray, threads: int, frames: int = 2400) -> float:
    """Frames per second detected by ``threads`` threads at once, each with its own detector, ``frames`` in all
    (the median of 3 runs)."""

    def work(detector: Detector) -> None:
        for _ in range(frames // threads):
            detector.blobs(image)

    rates = []
    for _ in range(3):
        pool = [threading.Thread(target=work, args=(Detector(),)) for _ in range(threads)]
        start = time.perf_counter()
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        rates.append(frames / (time.perf_counter() - start))
    return float(np.median(rates))


if __name__ == "__main__":
    main()
