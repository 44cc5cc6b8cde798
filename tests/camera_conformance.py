"""One conformance check of the camera interface (``mocapd.drivers.camera``) that every backend's camera passes.

``check_camera(camera, quiet=...)`` opens and closes the camera (also as a context manager), configures it,
reads frames and checks what each Frame promises: its shape and dtype, read-only pixels that it owns (they do not
change while the backend goes on filling its buffers), frame ids that only grow (also across a close and an
open), host times from the monotonic clock, and a DeviceTimeout within the timeout when no frame comes.
``quiet(camera)`` is a context manager in which no frame comes for more than 0.3 s (usually: external trigger
mode with nothing wired, as :func:`external_trigger` does); without it the timeout is not checked.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import ContextManager

import numpy as np
import pytest

from mocapd.daemon.errors import DeviceTimeout
from mocapd.drivers.camera import Camera, Frame, TriggerMode

TIMEOUT_S = 2.0


def read(camera: Camera, n: int) -> list[Frame]:
    """``n`` frames, triggering the camera in software mode."""
    frames = []
    software = camera.settings.trigger_mode is TriggerMode.SOFTWARE
    while len(frames) < n:
        if software:
            camera.software_trigger()
        for frame in camera.frames(timeout_s=TIMEOUT_S):
            frames.append(frame)
            if software or len(frames) == n:
                break
    return frames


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
        first = read(camera, n)
        kept = [f.pixels.copy() for f in first]
        later = read(camera, n)                       # the backend refills its buffers meanwhile
        for f, copy in zip(first, kept):
            np.testing.assert_array_equal(f.pixels, copy)
        check_frames(camera, first + later, t0_ns)
        assert camera.stats.frames == 2 * n
        assert camera.stats.dropped == later[-1].frame_id - first[0].frame_id + 1 - 2 * n

        camera.configure(exposure_us=1200.0)
        assert camera.settings.exposure_us == 1200.0
        check_frames(camera, read(camera, 2), t0_ns)

        if TriggerMode.SOFTWARE in camera.info.trigger_modes:
            camera.configure(trigger_mode=TriggerMode.SOFTWARE)
            check_frames(camera, read(camera, 3), t0_ns)

        if quiet is not None:
            with quiet(camera):
                start = time.monotonic()
                with pytest.raises(DeviceTimeout):
                    for i, _ in enumerate(camera.frames(timeout_s=0.3)):
                        assert i < 50, f"{camera.url}: frames keep coming when quiet"
                assert time.monotonic() - start < 0.3 + TIMEOUT_S
        camera.configure(trigger_mode=TriggerMode.FREE_RUN)
    assert not camera.is_open
    camera.close()                                    # twice is fine

    camera.open()
    try:
        again = read(camera, 3)
        assert again[0].frame_id > later[-1].frame_id
        check_frames(camera, again, t0_ns)
    finally:
        camera.close()
