"""Simulator rendering speed: frames per second of 1280×1024 with 40 markers on one core, against a plain copy of
the same frame measured in the same run, and the cost of a whole 8-camera frame set of the default world.

    .venv/bin/python bench/bench_render.py

Each figure is the median of 7 runs of 200 frames; the machine is shared, so read the ratios."""

import numpy as np

from mocapd.sim.render import SpotRenderer
from mocapd.sim.world import SimSpec, SimWorld
from timing import median_s

RUNS, FRAMES = 7, 200


def main() -> None:
    rng = np.random.default_rng(0)
    renderer = SpotRenderer((1280, 1024))
    centres = np.column_stack([rng.uniform(30, 1250, 40), rng.uniform(30, 994, 40)])
    diameters, peaks = rng.uniform(4, 15, 40), np.full(40, 200.0)
    frame = renderer.render(centres, diameters, peaks)
    copy_s = median_s(frame.copy, runs=RUNS, calls=FRAMES)
    render_s = median_s(lambda: renderer.render(centres, diameters, peaks), runs=RUNS, calls=FRAMES)
    print(f"render 1280x1024, 40 markers: {1 / render_s:,.0f} frames/s ({render_s * 1e3:.3f} ms; "
          f"{render_s / copy_s:.1f}x a plain copy of {copy_s * 1e3:.3f} ms); target >= 2000 frames/s")

    world = SimWorld(SimSpec())
    t = iter(np.arange(10_000) / 200 + 4.0)

    def frame_set() -> None:
        s = float(next(t))
        for c in range(len(world.cameras)):
            world.render(c, s, exposure_us=500.0, gain_db=0.0)

    set_s = median_s(frame_set, runs=RUNS, calls=FRAMES)
    print(f"default world, 8 cameras: one frame set in {set_s * 1e3:.2f} ms "
          f"({set_s * 200 * 100:.0f}% of one core at 200 Hz; {set_s / copy_s / 8:.1f}x a copy per camera)")


if __name__ == "__main__":
    main()
