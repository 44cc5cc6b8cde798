"""Simulator rendering speed on one core: a 1280×1024 frame with 40 markers, against a plain copy of the same frame
measured in the same run; a whole 8-camera frame set of the default world in process, with new frames and with buffer
pools (as ``mocapd run --sim`` has them); and what one of ``mocapd run --sim``'s render workers pays per 8-camera
frame set: the truth of its own cameras at that instant, and their frames (the messages to and from it aside); and
what both workers pay per 8-camera frame set, each rendering its cameras' requests one at a time or in one batch
(``SimWorld.render_many``: the cameras exposed on one pulse, waiting together).

    .venv/bin/python bench/bench_render.py

Each figure is the median of 7 runs of 200 frames or frame sets (the last: of 14 rounds of 100 sets, the batched and
the one-at-a-time taking turns, in CPU time); the machine is shared, so read the ratios."""

import time

import numpy as np
from timing import median_s, medians_s

from mocapd.daemon.cli.run import SIM_FRAME_BUFFERS, SIM_RENDER_PROCESSES
from mocapd.sim.render import SpotRenderer
from mocapd.sim.world import RenderRequest, SimSpec, SimWorld

RUNS, FRAMES = 7, 200


def main() -> None:
    rng = np.random.default_rng(0)
    renderer = SpotRenderer((1280, 1024))
    centres = np.column_stack([rng.uniform(30, 1250, 40), rng.uniform(30, 994, 40)])
    diameters, peaks = rng.uniform(4, 15, 40), np.full(40, 200.0)
    frame = renderer.render(centres, diameters, peaks)
    copy_s = median_s(frame.copy, runs=RUNS, calls=FRAMES)
    render_s = median_s(lambda: renderer.render(centres, diameters, peaks), runs=RUNS, calls=FRAMES)
    print(
        f"render 1280x1024, 40 markers: {1 / render_s:,.0f} frames/s ({render_s * 1e3:.3f} ms; "
        f"{render_s / copy_s:.1f}x a plain copy of {copy_s * 1e3:.3f} ms); target >= 2000 frames/s"
    )

    instants = iter(np.arange(1_000_000) / 200 + 4.0)

    def frame_set(world: SimWorld, cameras) -> None:
        t = float(next(instants))
        for c in cameras:
            world.render(c, t, exposure_us=500.0, gain_db=0.0)

    new, pooled = SimWorld(SimSpec()), SimWorld(SimSpec(frame_buffers=SIM_FRAME_BUFFERS))
    every = range(len(new.cameras))
    new_s = median_s(lambda: frame_set(new, every), runs=RUNS, calls=FRAMES)
    pooled_s = median_s(lambda: frame_set(pooled, every), runs=RUNS, calls=FRAMES)
    print(
        f"default world, 8 cameras: one frame set in {new_s * 1e3:.2f} ms with new frames "
        f"({new_s * 200 * 100:.0f}% of one core at 200 Hz; {new_s / copy_s / 8:.1f}x a copy per camera), "
        f"{pooled_s * 1e3:.2f} ms with buffer pools of {SIM_FRAME_BUFFERS}"
    )

    w, h = new.spec.rig.resolution

    def pools(cameras: range) -> dict[int, np.ndarray]:
        """A render worker's cameras' pools, in one block as ``RenderWorkers`` has them."""
        return dict(zip(cameras, np.empty((len(cameras), SIM_FRAME_BUFFERS, h, w), np.uint8)))

    own = range(0, len(new.cameras), SIM_RENDER_PROCESSES)  # render worker 0's cameras
    worker = SimWorld(SimSpec(frame_buffers=SIM_FRAME_BUFFERS), buffers=pools(own))
    share_s = median_s(lambda: frame_set(worker, own), runs=RUNS, calls=FRAMES)
    truth_s = median_s(lambda: worker.truth(float(next(instants)), worker.renders), runs=RUNS, calls=FRAMES)
    print(
        f"a render worker of mocapd run --sim (cameras {', '.join(map(str, own))}): {share_s * 1e3:.2f} ms per "
        f"frame set (the truth of its cameras {truth_s * 1e3:.2f} ms, their frames {(share_s - truth_s) * 1e3:.2f} "
        f"ms; {share_s * 100 * 100:.0f}% of one core at 100 Hz)"
    )

    workers = [
        SimWorld(
            SimSpec(frame_buffers=SIM_FRAME_BUFFERS), buffers=pools(range(k, len(new.cameras), SIM_RENDER_PROCESSES))
        )
        for k in range(SIM_RENDER_PROCESSES)
    ]

    def batches() -> None:
        t = float(next(instants))
        for each in workers:
            each.render_many([RenderRequest(c, t, 500.0, 0.0) for c in each.renders])

    batch_s, singly_s = medians_s(
        [batches, lambda: [frame_set(each, each.renders) for each in workers]],
        runs=2 * RUNS,
        calls=FRAMES // 2,
        clock=time.thread_time,
    )
    workers_of = "its render worker" if SIM_RENDER_PROCESSES == 1 else f"its {SIM_RENDER_PROCESSES} render workers"
    print(
        f"mocapd run --sim, {workers_of}, per 8-camera frame set (messages aside; CPU "
        f"time): {batch_s * 1e3:.2f} ms rendering each worker's cameras in one batch, {singly_s * 1e3:.2f} ms one at "
        f"a time ({batch_s / singly_s:.2f}x; {batch_s * 200 * 100:.0f}% of one core at 200 Hz)"
    )


if __name__ == "__main__":
    main()
