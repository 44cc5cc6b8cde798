"""The camera base class keeps its state right when a backend refuses a setting."""

import pytest

from mocapd.daemon.errors import DeviceError
from mocapd.drivers.camera import Camera, CameraInfo, TriggerMode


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
    cam.configure(exposure_us=5000)              # closed: checked at open()
    with pytest.raises(DeviceError):
        cam.open()
    assert not cam.is_open and cam.calls == ["open", "close"]
    with pytest.raises(RuntimeError, match="closed camera"):
        next(cam.frames(timeout_s=0.1))
