"""Session writing speed: 8 cameras × 40 centroids at 250 Hz (pulses, centroids, frame sets with their pose and
markers messages), centroids only and with raw frames of every camera every 10th frame (1280×1024 frames of the
default simulated world, PNG level 1), written by :class:`SessionWriter` with the default fsync policy.

    .venv/bin/python bench/bench_record.py [SECONDS]

It builds one second of records beforehand and writes it SECONDS times (default 10) as fast as it can into a
temporary directory, and reports the bytes per second of capture and the writer's CPU time (this thread's) per
second of capture, as a share of one core. The
machine is shared: CPU time is steadier than wall time."""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from message_support import kinematics, labelled_markers, stats  # noqa: E402

from mocapd.daemon.io.record.session import Manifest, SessionWriter  # noqa: E402
from mocapd.daemon.stages.assemble import FrameSet  # noqa: E402
from mocapd.daemon.stages.detect import Centroids  # noqa: E402
from mocapd.daemon.wire import messages  # noqa: E402
from mocapd.drivers.trigger import Pulse  # noqa: E402
from mocapd.sim.world import SimSpec, SimWorld  # noqa: E402

RATE_HZ, CAMERAS, MARKERS, RAW_EVERY = 250, 8, 40, 10


def one_second(raw: list[np.ndarray] | None) -> list[tuple[str, tuple]]:
    """The writer calls of one second of capture, built beforehand so that only writing is timed."""
    ids = tuple(f"cam{i}" for i in range(CAMERAS))
    rng = np.random.default_rng(0)
    uv = rng.uniform(0, 1024, (MARKERS, 2))
    one = np.ones(MARKERS)
    kin, _ = kinematics()
    calls = []
    for k in range(RATE_HZ):
        t_ns = 10**12 + k * 4_000_000
        calls.append(("write_pulse", (Pulse(1, k, k * 4000, t_ns, 0xFF, True),)))
        members = tuple(
            Centroids(cid, k, None, t_ns, t_ns + 2_000_000, uv, uv, one, one, one, np.zeros(MARKERS, np.uint8))
            for cid in ids
        )
        calls += [("write_centroids", (c,)) for c in members]
        fs = FrameSet(k, 1, k, k * 4000, t_ns, t_ns + 3_000_000, ids, members)
        calls.append(
            (
                "write_frame_set",
                (
                    fs,
                    [
                        messages.pose(fs, kin, stats_by_camera(ids), t_publish_ns=t_ns + 4_000_000),
                        messages.markers(fs, labelled_markers(), t_publish_ns=t_ns + 4_000_000),
                    ],
                ),
            )
        )
        if raw is not None and k % RAW_EVERY == 0:
            calls += [("write_raw", (cid, k, pixels)) for cid, pixels in zip(ids, raw)]
    return calls


def write(directory: Path, seconds: int, raw: list[np.ndarray] | None) -> tuple[int, float]:
    """(bytes, writer CPU seconds) of ``seconds`` of capture."""
    calls = one_second(raw)
    writer = SessionWriter(directory, Manifest(tuple(f"cam{i}" for i in range(CAMERAS)), RATE_HZ))
    cpu0 = time.thread_time()
    for _ in range(seconds):
        for name, args in calls:
            getattr(writer, name)(*args)
            if writer.sync_due(time.monotonic_ns()) <= 0:
                writer.sync()
    writer.close()
    return writer.bytes, time.thread_time() - cpu0


def stats_by_camera(ids: tuple[str, ...]) -> dict:
    base = next(iter(stats().values()))
    return {cid: base for cid in ids}


def main() -> None:
    seconds = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    world = SimWorld(SimSpec())
    raw = [world.render(c, 4.0, exposure_us=500.0, gain_db=0.0) for c in range(CAMERAS)]
    with tempfile.TemporaryDirectory() as tmp:
        for name, frames in (("centroids only", None), (f"raw frames every {RAW_EVERY}th", raw)):
            size, cpu_s = write(Path(tmp) / name.replace(" ", "-"), seconds, frames)
            print(
                f"record {CAMERAS} cameras x {MARKERS} centroids @ {RATE_HZ} Hz, {name}: "
                f"{size / seconds / 1e6:.2f} MB/s, writer CPU {100 * cpu_s / seconds:.1f}% of one core "
                f"({seconds:g} s of capture)"
            )


if __name__ == "__main__":
    main()
