"""The camera base class keeps its state right when a backend refuses a setting; a frame lends its pixels until it
is released."""

import numpy as np
import pytest

from mocapd.daemon.core.errors import DeviceError
from mocapd.drivers.camera import Camera, CameraInfo, Frame, FrameReleased, FrameStatus, TriggerMode


class Picky(Camera):
    """A backend that refuses exposures above 1000 µs, and records its lifecycle."""

    def __init__(self):
        super().__init__("picky://0")
        self.calls = []

    @property
    def info(self):
        return CameraInfo("picky", self.url, (4, 4), trigger_modes=(TriggerMode.FREE_RUN,))

    def _open(self):
        self.calls.append("open")

    def _close(self):
        self.calls.append("close")

    def _apply(self, settings):
        if settings.exposure_us > 1000:
            raise DeviceError(f"{self.url}: exposure {settings.exposure_us} µs is out of range")

    def _frames(self, timeout_s):
        return iter(())


def test_a_refused_setting_leaves_the_settings_as_they_were():
    cam = Picky().open()
    with pytest.raises(DeviceError, match="out of range"):
        cam.configure(exposure_us=5000)
    assert cam.settings.exposure_us == 500.0
    assert cam.configure(exposure_us=800).exposure_us == 800 == cam.settings.exposure_us
    with pytest.raises(ValueError, match="not supported"):
        cam.configure(trigger_mode=TriggerMode.EXTERNAL)
    assert cam.settings.trigger_mode is TriggerMode.FREE_RUN


def test_an_open_that_fails_to_apply_the_settings_closes_the_device():
    cam = Picky()
    cam.configure(exposure_us=5000)  # closed: checked at open()
    with pytest.raises(DeviceError):
        cam.open()
    assert not cam.is_open and cam.calls == ["open", "close"]
    with pytest.raises(RuntimeError, match="closed camera"):
        next(cam.frames(timeout_s=0.1))


def test_a_frame_lends_its_pixels_until_it_is_released_and_gives_them_back_once():
    given_back = []
    pixels = np.arange(12, dtype=np.uint8).reshape(3, 4)
    frame = Frame("c", 7, None, 0, 0, FrameStatus.OK, pixels, lambda: given_back.append(7))
    kept = frame.copy()
    with frame as same:
        assert same is frame and frame.pixels is pixels and not pixels.flags.writeable and not given_back
    frame.release()
    assert given_back == [7]  # once, however often it is released
    for read in (lambda: frame.pixels, frame.copy):
        with pytest.raises(FrameReleased, match=r"c: frame 7 was released"):
            read()
    assert "frame_id=7" in repr(frame)
    with pytest.raises(AttributeError, match="no attribute 'pixel'"):
        frame.pixel
    assert kept.on_release is None and not np.shares_memory(kept.pixels, pixels) and not kept.pixels.flags.writeable
    np.testing.assert_array_equal(kept.pixels, pixels)


def test_a_frame_is_released_when_its_block_raises():
    frame = Frame("c", 1, None, 0, 0, FrameStatus.OK, np.zeros((2, 2), np.uint8))
    with pytest.raises(ZeroDivisionError), frame:
        1 / 0
    with pytest.raises(FrameReleased):
        frame.pixels
