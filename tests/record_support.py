"""Helpers for the recording tests: deterministic records, a small simulated capture (sim cameras fired pulse by
pulse, real detection, the hardware assembler, real published messages) and comparisons."""

from __future__ import annotations

import time

import numpy as np
from message_support import kinematics, labelled_markers, stats

from mocapd.daemon.core.config import SyncConfig
from mocapd.daemon.io.record.session import Manifest
from mocapd.daemon.stages.assemble import FrameSet, HardwareAssembler
from mocapd.daemon.stages.detect import Centroids, Detector
from mocapd.daemon.wire import messages
from mocapd.drivers.camera import Frame, TriggerMode
from mocapd.drivers.trigger import Pulse

CAMERAS = ("cam0", "cam1", "cam2")
PERIOD_US = 10_000


def manifest(cameras: tuple[str, ...] = CAMERAS, *, rate_hz: float = 100.0, **changes) -> Manifest:
    return Manifest(cameras, rate_hz, config='[sync]\nmode = "hardware"\n', name="test", **changes)


def centroids(camera_id: str, frame_id: int, *, trigger_index: int | None = None) -> Centroids:
    """Centroids whose every value follows from ``(camera_id, frame_id)``: 0 to 5 of them."""
    rng = np.random.default_rng([*camera_id.encode(), frame_id])
    n = int(rng.integers(0, 6))
    return Centroids(
        camera_id,
        frame_id,
        trigger_index,
        10**12 + frame_id * 10_007,
        10**9 + frame_id * 9_999,
        rng.uniform(0, 1280, (n, 2)),
        rng.uniform(0, 1280, (n, 2)),
        rng.uniform(3, 40, n),
        rng.uniform(2, 7, n),
        rng.uniform(0.7, 1, n),
        rng.integers(0, 4, n).astype(np.uint8),
    )


def pulse(k: int, *, exposed: int | None = 0b111) -> Pulse:
    return Pulse(1, k, 1_000_000 + k * PERIOD_US, 10**9 + k * PERIOD_US * 1000, exposed, exposed is not None)


def frame_set(
    k: int, members: tuple[Centroids | None, ...], cameras: tuple[str, ...] = CAMERAS, *, skew_ns: int | None = None
) -> FrameSet:
    return FrameSet(
        k, 1, k, 1_000_000 + k * PERIOD_US, 10**9 + k * 10**7, 10**9 + k * 10**7 + 2_000_000, cameras, members, skew_ns
    )


def published(fs: FrameSet, seed: int = 0) -> list[list[bytes]]:
    """The pose and markers messages of ``fs`` as the publisher would send them (example stage outputs)."""
    kin, _ = kinematics(seed=seed)
    return [
        messages.pose(fs, kin, stats(), t_publish_ns=fs.t_complete_ns + 500_000),
        messages.markers(fs, labelled_markers(), t_publish_ns=fs.t_complete_ns + 500_000),
    ]


def assert_same_centroids(a: Centroids | None, b: Centroids | None) -> None:
    assert (a is None) == (b is None)
    if a is None:
        return
    for name in ("camera_id", "frame_id", "trigger_index", "t_device_ns", "t_host_ns"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("uv_px", "raw_px", "area_px", "diameter_px", "roundness", "flags"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name


def assert_same_frame_set(a: FrameSet, b: FrameSet) -> None:
    for name in ("frame", "run", "index", "t_board_us", "t_trigger_ns", "t_complete_ns", "camera_ids", "skew_ns"):
        assert getattr(a, name) == getattr(b, name), name
    for x, y in zip(a.centroids, b.centroids, strict=True):
        assert_same_centroids(x, y)


def sim_capture(n: int, *, cameras: int = 3, seed: int = 1):
    """``n`` pulses of a small simulated rig (frames that know their trigger index), detected and assembled as
    the runtime does. Returns ``(events, frame_sets, frames)``: the pulses and centroids in arrival order, the
    frame sets, and per camera its frames."""
    from mocapd.sim import rig
    from mocapd.sim.world import SimSpec, SimWorld

    world = SimWorld(
        SimSpec(
            seed=seed, rig=rig.RigSpec(cameras=cameras, resolution=(320, 256), focal_px=300.0), knows_trigger_index=True
        )
    )
    cams = [world.camera(f"cam{i}") for i in range(cameras)]
    ids = tuple(c.camera_id for c in cams)
    detector = Detector()
    assembler = HardwareAssembler(ids, SyncConfig(deadline_ms=1000.0))  # a slow frame on a busy machine is not late
    events: list[Pulse | Centroids] = []
    sets: list[FrameSet] = []
    frames: dict[str, list[Frame]] = {cid: [] for cid in ids}
    for cam in cams:
        cam.configure(trigger_mode=TriggerMode.EXTERNAL)
        cam.open()
    streams = [cam.frames(timeout_s=1.0) for cam in cams]
    t_board_us = 1_000_000
    for k in range(n):
        t_board_us += PERIOD_US
        world.line.fire(k, t_board_us)
        p = Pulse(1, k, t_board_us, time.monotonic_ns(), 0, True)
        events.append(p)
        sets += assembler.process(p, now_ns=time.monotonic_ns())
        for cid, stream in zip(ids, streams):
            frame = next(stream)
            frames[cid].append(frame)
            c = detector.process(frame)
            events.append(c)
            sets += assembler.process(c, now_ns=time.monotonic_ns())
    for cam in cams:
        cam.close()
    return events, sets, frames
