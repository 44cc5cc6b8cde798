"""Speed from a frame set's centroids to labelled 3-D markers (correspondence, triangulation, identification), on
one core, while tracking a walking subject: the daemon's steady state.

    .venv/bin/python bench/bench_reconstruct.py

Frame sets are the simulator's (tests/reconstruct_support.py): the true projections of the visible markers, with
the body's occlusion and 0.05 px of noise, at 100 Hz. The headline case is 8 cameras × 40 markers (target: median
≤ 1 ms). Then the cost with 20, 40, 80 and 160 markers (the BMC set without its iliac crests and second metatarsal
heads; one, two and four subjects wearing the 40-marker set, in a volume that grows with them, so that the marker
density in the images stays about the same), with 4, 8 and 16 cameras, and once without the tracker's predictions
(every frame reconstructed from scratch, as after losing everything), and once with the linear DLT instead of
the maximum-likelihood refinement. Each frame set is timed on its own; the machine is shared, so read the ratios
as well as the times.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
import reconstruct_support as support  # noqa: E402

from mocapd.daemon.stages.identify.pipeline import MarkerPipeline  # noqa: E402
from mocapd.daemon.stages.model.subject import calibrate  # noqa: E402
from mocapd.daemon.stages.reconstruct.correspond import CorrespondConfig  # noqa: E402

WALK_S = 5.0
PASSES = 3
"""Each case runs its walk this many times (a fresh pipeline each time), to even out a shared machine."""
WARM_UP = 50
"""Frame sets processed before timing starts (the tracker settles into walking)."""
MARKERSET_20 = support.TEST_DATA / "reconstruct" / "bmc-cortex-20.toml"


def pipeline_for(session: support.Session, settings: CorrespondConfig = CorrespondConfig()) -> MarkerPipeline:
    """A pipeline tracking the session's subjects, calibrated on their true standing pose (the static labelling
    is not part of the per-frame cost)."""
    static = session.static()
    positions = np.stack([np.where(f.visible.sum(axis=0)[:, None] >= 2, f.truth_mm, np.nan) for f in static])
    pipeline = MarkerPipeline(session.calibration, session.markerset, correspond=settings)
    subject = calibrate(session.markerset, positions)
    pipeline.tracker.start(positions[-1], subject)
    return pipeline


def timed(
    session: support.Session, *, predictions: bool = True, settings: CorrespondConfig = CorrespondConfig()
) -> tuple[np.ndarray, int]:
    """Per-frame times (s) over :data:`PASSES` passes of the walk, and the markers worn per frame (the most seen
    by two cameras)."""
    frames = list(session.walk(WALK_S))
    times = []
    for _ in range(PASSES):
        pipeline = pipeline_for(session, settings)
        for k, frame in enumerate(frames):
            start = time.perf_counter()
            if predictions:
                pipeline.process(frame.centroids)
            else:
                pipeline.reconstructor.process(frame.centroids)
            if k >= WARM_UP:
                times.append(time.perf_counter() - start)
    worn = max(int((f.visible.sum(axis=0) >= 2).sum()) for f in frames)
    return np.array(times), worn


def line(label: str, times: np.ndarray, reference: float | None = None) -> str:
    p50, p99 = np.median(times) * 1e3, np.percentile(times, 99) * 1e3
    ratio = f" ({p50 / reference:.2f}x the 8 x 40 median)" if reference else ""
    return f"{label:44s} p50 {p50:6.3f} ms  p99 {p99:6.3f} ms over {len(times)} frame sets{ratio}"


def main() -> None:
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    head, worn = timed(support.Session(render=False))
    reference = float(np.median(head)) * 1e3
    print(line(f"8 cameras x {worn} markers (target p50 <= 1 ms)", head))
    for label, kwargs in (("20", {"markerset": MARKERSET_20}), ("80", {"subjects": 2}), ("160", {"subjects": 4})):
        times, worn = timed(support.Session(render=False, **kwargs))
        print(line(f"8 cameras x {worn} markers", times, reference))
    for cameras in (4, 16):
        times, worn = timed(support.Session(render=False, cameras=cameras))
        print(line(f"{cameras} cameras x {worn} markers", times, reference))
    times, worn = timed(support.Session(render=False), predictions=False)
    print(line(f"8 cameras x {worn} markers, no predictions", times, reference))
    times, worn = timed(support.Session(render=False), settings=CorrespondConfig(refine_steps=0))
    print(line(f"8 cameras x {worn} markers, linear DLT", times, reference))


if __name__ == "__main__":
    main()
