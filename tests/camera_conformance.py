"""One conformance check of the camera interface (``mocapd.drivers.camera``) that every backend's camera passes.

``check_camera(camera, quiet=...)`` opens and closes the camera (also as a context manager), configures it,
reads frames and checks what each Frame promises: its shape and dtype, read-only pixels that never change until the
frame is released (while the backend fills its buffers again and again, and across a close and an open), and can no
longer be read once it is, frame ids that only grow (also across a close and an open), host times from the
monotonic clock, and a DeviceTimeout within the timeout when no frame comes. Give a camera that has a pool of
buffers a small one (2 to 4), which the check goes round many times. ``quiet(camera)`` is a context manager in
which no frame comes for more than 0.3 s (usually: external trigger mode with nothing wired, as
:func:`external_trigger` does); without it the timeout is not checked.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import ContextManager

import numpy as np
import pytest

from mocapd.daemon.core.errors import DeviceTimeout
from mocapd.drivers.camera import Camera, Frame, FrameReleased, TriggerMode

TIMEOUT_S = 2.0
ROUND = 4
"""Frames that go round a small pool."""


def read(camera: Camera, n: int, *, release: bool = False) -> list[Frame]:
    """``n`` frames, triggering the camera in software mode. With ``release``: their copies, each frame released
    (and checked to be) before the next comes."""
    frames = []
    software = camera.settings.trigger_mode is TriggerMode.SOFTWARE
    while len(frames) < n:
        if software:
            camera.software_trigger()
        for frame in camera.frames(timeout_s=TIMEOUT_S):
            if release:
                with frame:
                    copy = frame.copy()
                assert_released([frame])
                frame = copy
            frames.append(frame)
            if software or len(frames) == n:
                break
    return frames


def assert_released(frames: list[Frame]) -> None:
    for f in frames:
        with pytest.raises(FrameReleased, match=f"frame {f.frame_id} was released"):
            f.pixels


def check_frames(camera: Camera, frames: list[Frame], t0_ns: int) -> None:
    width, height = camera.info.resolution
    for f in frames:
        assert f.camera_id == camera.camera_id
        assert f.pixels.shape == (height, width)
        assert f.pixels.dtype in (np.uint8, np.uint16)
        assert not f.pixels.flags.writeable
        with pytest.raises(ValueError):
            f.pixels[0, 0] = 1
        assert t0_ns <= f.t_host_ns <= time.monotonic_ns()
        assert isinstance(f.t_device_ns, int)
    ids = [f.frame_id for f in frames]
    assert all(b > a for a, b in zip(ids, ids[1:])), ids
    host = [f.t_host_ns for f in frames]
    assert host == sorted(host)


def assert_unchanged(frames: list[Frame], pixels: list[np.ndarray]) -> None:
    for f, p in zip(frames, pixels, strict=True):
        np.testing.assert_array_equal(f.pixels, p, err_msg=f"{f.camera_id}: frame {f.frame_id} changed")


@contextlib.contextmanager
def external_trigger(camera: Camera) -> Iterator[None]:
    camera.configure(trigger_mode=TriggerMode.EXTERNAL)
    yield
    camera.configure(trigger_mode=TriggerMode.FREE_RUN)


def check_camera(camera: Camera, *, quiet: Callable[[Camera], ContextManager] | None, n: int = 12) -> None:
    """Run the whole check on an unopened ``camera``; it is closed again at the end."""
    assert not camera.is_open
    with pytest.raises(RuntimeError):
        next(camera.frames(timeout_s=TIMEOUT_S))
    settings = camera.configure(exposure_us=800.0, rate_hz=100.0, trigger_mode=TriggerMode.FREE_RUN)
    assert (settings.exposure_us, settings.rate_hz) == (800.0, 100.0)
    with pytest.raises(ValueError):
        camera.configure(exposure_us=-1.0)
    assert camera.settings.exposure_us == 800.0

    t0_ns = time.monotonic_ns()
    with camera as same:
        assert same is camera and camera.is_open
        first = read(camera, n)  # none released: a pool runs dry
        kept = [np.array(f.pixels) for f in first]
        later = read(camera, n)  # the backend fills its buffers meanwhile
        assert_unchanged(first, kept)
        check_frames(camera, first + later, t0_ns)
        assert camera.stats.frames == 2 * n
        assert camera.stats.dropped == later[-1].frame_id - first[0].frame_id + 1 - 2 * n

        copies = [f.copy() for f in first]
        assert not any(np.shares_memory(c.pixels, f.pixels) for c, f in zip(copies, first))
        for f in first + later + first[:1]:  # twice is fine
            f.release()
        assert_released(first + later)
        dry = camera.stats.dry_copies
        check_frames(camera, read(camera, ROUND, release=True), t0_ns)
        assert camera.stats.dry_copies == dry  # a consumer that releases each frame never runs a pool dry
        assert_unchanged(copies, kept)

        (held,) = read(camera, 1)  # held while more than a pool come, across a close and an open
        held_pixels = np.array(held.pixels)
        camera.configure(exposure_us=1200.0)
        assert camera.settings.exposure_us == 1200.0
        check_frames(camera, read(camera, 2, release=True), t0_ns)

        if TriggerMode.SOFTWARE in camera.info.trigger_modes:
            camera.configure(trigger_mode=TriggerMode.SOFTWARE)
            check_frames(camera, read(camera, 3, release=True), t0_ns)

        if quiet is not None:
            with quiet(camera):
                start = time.monotonic()
                with pytest.raises(DeviceTimeout):
                    for i, frame in enumerate(camera.frames(timeout_s=0.3)):
                        frame.release()
                        assert i < 50, f"{camera.url}: frames keep coming when quiet"
                assert time.monotonic() - start < 0.3 + TIMEOUT_S
        camera.configure(trigger_mode=TriggerMode.FREE_RUN)
    assert not camera.is_open
    camera.close()  # twice is fine

    camera.open()
    try:
        again = read(camera, 3, release=True)
        assert again[0].frame_id > later[-1].frame_id
        check_frames(camera, again, t0_ns)
        assert_unchanged([held], [held_pixels])
    finally:
        held.release()
        camera.close()
