"""The V4L2 backend. This machine has no video device and can load no kernel module, so these tests run linuxpy's
own code against a stand-in for the kernel driver (``fake_v4l2``: its ioctls and select are the one mock).
``MOCAPD_TEST_V4L2=/dev/videoN`` runs the conformance check on a real device as well."""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

pytest.importorskip("linuxpy", reason="linuxpy is not installed (pip install 'mocapd[v4l2]')")

from camera_conformance import check_camera  # noqa: E402
from fake_v4l2 import FakeKernel  # noqa: E402
from linuxpy.video.device import BufferFlag  # noqa: E402

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout  # noqa: E402
from mocapd.drivers import v4l2  # noqa: E402
from mocapd.drivers.camera import FrameStatus, TriggerMode  # noqa: E402
from mocapd.drivers.registry import camera_for_url  # noqa: E402

W, H = 64, 48


@pytest.fixture
def kernel(tmp_path, monkeypatch):
    fake = FakeKernel(tmp_path / "video0", size=(W, H))
    fake.install(monkeypatch)
    return fake


def url(kernel: FakeKernel, query: str = "") -> str:
    return f"v4l2://{kernel.path}{query}"


def grey(value: int) -> bytes:
    return bytes([value % 256]) * (W * H)


class Feeder:
    """The device's own clock: a frame every millisecond while running, sequence numbers counting on."""

    def __init__(self, kernel: FakeKernel):
        self.kernel, self.sequence = kernel, 0
        self.running, self.stop = threading.Event(), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self.stop.wait(0.001):
            if self.running.is_set() and self.kernel.streaming:
                self.kernel.capture(grey(self.sequence), sequence=self.sequence, timestamp_ns=time.monotonic_ns())
                self.sequence += 1

    @contextlib.contextmanager
    def paused(self, _camera) -> Iterator[None]:
        self.running.clear()
        yield
        self.running.set()


@pytest.fixture
def feeder(kernel):
    f = Feeder(kernel)
    f.running.set()
    f.thread.start()
    yield f
    f.stop.set()
    f.thread.join()


def test_v4l2_camera_passes_the_conformance_check(kernel, feeder):
    check_camera(camera_for_url(url(kernel, "?buffers=2")), quiet=feeder.paused)


@pytest.mark.skipif(
    "MOCAPD_TEST_V4L2" not in os.environ,
    reason="no video device here: set MOCAPD_TEST_V4L2=/dev/videoN to test a real one",
)
def test_real_device_passes_the_conformance_check():
    check_camera(camera_for_url(f"v4l2://{os.environ['MOCAPD_TEST_V4L2']}"), quiet=None)


# --- formats, rate, exposure ---------------------------------------------------------------------------------------


def test_yuyv_is_reduced_to_its_luma(tmp_path, monkeypatch):
    kernel = FakeKernel(tmp_path / "video3", formats=("YUYV",), size=(W, H))
    kernel.install(monkeypatch)
    luma = np.random.default_rng(1).integers(0, 256, (H, W), dtype=np.uint8)
    yuyv = np.stack([luma, np.full_like(luma, 128)], axis=2).tobytes()  # Y0 U Y1 V ...: chroma 128
    with camera_for_url(url(kernel)) as camera:
        assert camera.info.pixel_format == "YUYV" and kernel.fourcc == "YUYV"
        kernel.capture(yuyv, sequence=0, timestamp_ns=1)
        frame = next(camera.frames(timeout_s=1.0))
    assert frame.pixels.dtype == np.uint8
    np.testing.assert_array_equal(frame.pixels, luma)


def test_y16_gives_uint16_pixels(tmp_path, monkeypatch):
    kernel = FakeKernel(tmp_path / "video4", formats=("GREY", "Y16"), size=(W, H))
    kernel.install(monkeypatch)
    image = np.arange(W * H, dtype="<u2").reshape(H, W) * 13
    with camera_for_url(url(kernel, "?pixel_format=Y16")) as camera:
        kernel.capture(image.tobytes(), sequence=0, timestamp_ns=1)
        frame = next(camera.frames(timeout_s=1.0))
    assert frame.pixels.dtype == np.uint16
    np.testing.assert_array_equal(frame.pixels, image)


def test_size_and_rate_reach_the_driver(kernel):
    camera = camera_for_url(url(kernel, "?size=320x240"))
    camera.configure(rate_hz=60.0)
    with camera:
        assert (kernel.width, kernel.height) == (320, 240) and camera.info.resolution == (320, 240)
        assert kernel.fps == (1, 60) and kernel.streaming
        camera.configure(rate_hz=90.0)  # the rate changes only with the stream stopped
        assert kernel.fps == (1, 90) and kernel.streaming
        assert kernel.ioctls["STREAMOFF"] == 1
    assert not kernel.streaming and not kernel.buffers


def test_exposure_is_set_in_100_us_steps_with_auto_exposure_off(kernel, caplog):
    camera = camera_for_url(url(kernel))
    camera.configure(exposure_us=2000.0)
    with camera:
        assert kernel.controls[v4l2.v4l2.ControlID.EXPOSURE_AUTO].value == v4l2.MANUAL_EXPOSURE
        assert kernel.controls[v4l2.v4l2.ControlID.EXPOSURE_ABSOLUTE].value == 20
        with pytest.raises(ValueError, match=r"exposure_us 900000 out of the device's range 100\.\.500000"):
            camera.configure(exposure_us=900_000.0)
        with caplog.at_level(logging.WARNING):
            camera.configure(exposure_us=500.0, gain_db=6.0)
            camera.configure(gain_db=3.0)
        assert [r.message for r in caplog.records].count(
            f"{camera.url}: V4L2 gains have no unit: gain_db 6 is not applied"
        ) == 1
        assert kernel.controls[v4l2.v4l2.ControlID.GAIN].value == 32  # untouched
        with pytest.raises(ValueError, match="trigger mode external is not supported"):
            camera.configure(trigger_mode=TriggerMode.EXTERNAL)


@pytest.mark.parametrize(
    "formats, query, message",
    [
        (("GREY", "YUYV"), "?pixel_format=Y16", "no Y16 format .the device offers GREY, YUYV."),
        (("MJPG",), "", "no mono or YUYV format .the device offers MJPEG."),
        (("GREY",), "?size=1920x1080", "asked for 1920x1080 GREY, the device gives 640x480 GREY"),
    ],
)
def test_what_the_device_cannot_do_is_a_config_error_at_open(tmp_path, monkeypatch, formats, query, message):
    kernel = FakeKernel(tmp_path / "video5", formats=formats)
    kernel.install(monkeypatch)
    with pytest.raises(ConfigError, match=message):
        camera_for_url(url(kernel, query)).open()


@pytest.mark.parametrize(
    "bad, message",
    [
        ("v4l2://dev/video0", "expected v4l2:///dev/videoN"),
        ("v4l2:///dev/video0?pixel_format=MJPG", "pixel_format='MJPG': expected one of GREY"),
        ("v4l2:///dev/video0?size=big", "size='big': expected WIDTHxHEIGHT"),
    ],
)
def test_bad_urls_are_config_errors(bad, message):
    with pytest.raises(ConfigError, match=message):
        camera_for_url(bad)


def test_a_missing_device_is_a_device_error(tmp_path):
    with pytest.raises(DeviceError, match="cannot open .*/video7: No such file"):
        camera_for_url(f"v4l2://{tmp_path}/video7").open()


# --- frames: sequence, timestamps, status, loss ------------------------------------------------------------------


def test_sequence_gaps_are_dropped_frames_and_the_32_bit_counter_wraps(kernel):
    with camera_for_url(url(kernel)) as camera:
        ids = []
        for sequence in (2**32 - 3, 2**32 - 2, 1, 2):  # 2**32 - 1 and 0 were dropped by the driver
            kernel.capture(grey(sequence), sequence=sequence, timestamp_ns=sequence)
            frame = next(camera.frames(timeout_s=1.0))
            ids.append(frame.frame_id)
            assert frame.pixels[0, 0] == sequence % 256
    assert ids == [2**32 - 3, 2**32 - 2, 2**32 + 1, 2**32 + 2]
    assert camera.stats.dropped == 2


@pytest.mark.parametrize("source, sign", [(BufferFlag.TSTAMP_SRC_SOE, +1), (BufferFlag.TSTAMP_SRC_EOF, -1)])
def test_device_time_is_the_kernel_timestamp_moved_to_mid_exposure(kernel, source, sign):
    camera = camera_for_url(url(kernel))
    camera.configure(exposure_us=4000.0)
    with camera:
        stamp_ns = time.monotonic_ns()
        kernel.capture(grey(0), sequence=0, timestamp_ns=stamp_ns, flags=source)
        before_ns = time.monotonic_ns()
        frame = next(camera.frames(timeout_s=1.0))
    assert frame.t_device_ns == stamp_ns // 1000 * 1000 + sign * 2_000_000
    assert before_ns <= frame.t_host_ns <= time.monotonic_ns()


def test_timestamps_off_the_monotonic_clock_are_warned_about_once(kernel, caplog):
    with camera_for_url(url(kernel)) as camera, caplog.at_level(logging.WARNING):
        for sequence in range(2):
            kernel.capture(grey(0), sequence=sequence, timestamp_ns=5, flags=BufferFlag.TIMESTAMP_COPY)
            next(camera.frames(timeout_s=1.0))
    assert sum("not on the monotonic clock" in r.message for r in caplog.records) == 1


def test_erroneous_and_short_buffers_are_incomplete_and_every_buffer_is_queued_again(kernel):
    with camera_for_url(url(kernel, "?buffers=2")) as camera:
        statuses = []
        for sequence in range(9):
            data, flags = grey(7), 0
            if sequence % 3 == 1:
                flags = BufferFlag.ERROR
            elif sequence % 3 == 2:
                data = data[: len(data) // 2]
            kernel.capture(data, sequence=sequence, timestamp_ns=1, flags=flags)
            frame = next(camera.frames(timeout_s=1.0))
            statuses.append(frame.status)
            assert len(kernel.queued) == 2  # the buffer went back before the frame came out
        short = frame.pixels
    assert statuses == [FrameStatus.OK, FrameStatus.INCOMPLETE, FrameStatus.INCOMPLETE] * 3
    assert camera.stats.incomplete == 6
    assert (short[: H // 2] == 7).all() and (short[H // 2 :] == 0).all()


def test_no_frame_is_a_timeout_and_an_unplugged_device_is_lost_not_fatal(kernel):
    camera = camera_for_url(url(kernel))
    with camera:
        start = time.monotonic()
        with pytest.raises(DeviceTimeout, match="no frame within 0.2 s"):
            next(camera.frames(timeout_s=0.2))
        assert 0.2 <= time.monotonic() - start < 1.0
        assert camera.stats.timeouts == 1
        kernel.unplug()
        with pytest.raises(DeviceLost, match="the device is gone"):
            next(camera.frames(timeout_s=1.0))
        assert camera.stats.lost == 1 and not camera.is_open
    kernel.replug()
    with camera:
        kernel.capture(grey(1), sequence=0, timestamp_ns=1)
        assert next(camera.frames(timeout_s=1.0)).status is FrameStatus.OK


def test_discovery_lists_capture_devices_and_their_mono_formats(kernel, tmp_path):
    (tmp_path / "video9").write_bytes(b"not a device")
    (found,) = v4l2.discover(str(tmp_path))
    assert found.url == f"v4l2://{kernel.path}"
    assert found.description == "Fake Camera (fakecam, usb-fake-1): GREY, YUYV"
