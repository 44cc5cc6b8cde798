"""The OAK backend. depthai 3 cannot build a camera pipeline without a device, so the frame-consuming side runs
here on depthai's own objects: a host-only pipeline whose ThreadedHostNode plays the sensor, sending GRAY8
``ImgFrame`` messages to a real ``MessageQueue`` and obeying ``CameraControl`` messages from a real input queue.
The device side runs with ``MOCAPD_TEST_OAK=MXID`` on a real OAK."""

from __future__ import annotations

import datetime
import os
import time

os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", "500")  # ms: a missing device fails fast (read once)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

dai = pytest.importorskip("depthai", reason="depthai is not installed (pip install 'mocapd[oak]')")

from camera_conformance import check_camera, external_trigger  # noqa: E402

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout  # noqa: E402
from mocapd.drivers import oak  # noqa: E402
from mocapd.drivers.camera import CameraSettings, FrameStatus, TriggerMode  # noqa: E402
from mocapd.drivers.registry import camera_for_url  # noqa: E402

W, H = 64, 40


class HostSensor(dai.node.ThreadedHostNode):
    """A mono sensor played on the host: GRAY8 frames at ``rate_hz`` (none in external-trigger mode, as with no
    pulse wired), each stamped like depthai stamps them (device time at the end of exposure, the exposure and
    ISO in the frame's camera settings) and showing the latest CameraControl's exposure."""

    def __init__(self, settings: CameraSettings, size: tuple[int, int], skip: frozenset[int] = frozenset()):
        super().__init__()
        self.out = self.createOutput()
        self.control = self.createInput()
        self.settings, self.size, self.skip = settings, size, skip
        self.exposure_us, self.iso = round(settings.exposure_us), oak.iso_for_gain(settings.gain_db)

    def run(self) -> None:
        period_s = 1 / self.settings.rate_hz
        sequence, stamp = 0, datetime.timedelta(seconds=100)
        due = time.monotonic()
        try:
            while self.isRunning():
                due += period_s
                while (left_s := due - time.monotonic()) > 0:  # the sensor's clock; controls wake it
                    control = self.control.get(datetime.timedelta(seconds=left_s))
                    if control is not None:
                        self.exposure_us = control.getExposureTime() // datetime.timedelta(microseconds=1)
                        self.iso = control.getSensitivity()
                if self.settings.trigger_mode is not TriggerMode.EXTERNAL and sequence not in self.skip:
                    self.out.send(self.frame(sequence, stamp))
                sequence, stamp = sequence + 1, stamp + datetime.timedelta(seconds=period_s)
        except dai.MessageQueue.QueueException:
            pass  # the pipeline stopped

    def frame(self, sequence: int, stamp: datetime.timedelta) -> dai.ImgFrame:
        return gray_frame(sequence, stamp, self.size, self.exposure_us, self.iso)


def gray_frame(
    sequence: int, stamp: datetime.timedelta, size: tuple[int, int], exposure_us: int = 1000, iso: int = 100
) -> dai.ImgFrame:
    """A GRAY8 ImgFrame as a mono sensor sends it: every pixel ``sequence % 256``."""
    width, height = size
    img = dai.ImgFrame()
    img.setType(dai.ImgFrame.Type.GRAY8)
    img.setWidth(width)
    img.setHeight(height)
    img.setStride(width)
    img.setData(np.full(width * height, sequence % 256, np.uint8))
    img.setSequenceNum(sequence)
    img.setTimestampDevice(stamp)
    camera = img.cam
    camera.exposureTimeUs, camera.sensitivityIso = exposure_us, iso
    img.cam = camera
    return img


def host_sensor(camera: oak.OakCamera, settings: CameraSettings, skip: frozenset[int] = frozenset()) -> oak.Sensor:
    """The sensor builder of :class:`oak.OakCamera`, on a host-only pipeline."""
    pipeline = dai.Pipeline(False)
    node = pipeline.create(HostSensor, settings, camera.size, skip)
    frames = node.out.createOutputQueue(camera.queue_size, False)
    controls = node.control.createInputQueue()
    pipeline.start()

    def stop() -> None:
        pipeline.stop()
        pipeline.wait()  # the node's thread has ended: dropping the pipeline will not wait for it

    return oak.Sensor(frames, controls, stop)


def host_camera(query: str = "", **sensor) -> oak.OakCamera:
    return oak.OakCamera(f"oak://HOST{query}", build=lambda c, s: host_sensor(c, s, **sensor))


def test_the_frame_consuming_side_passes_the_conformance_check():
    camera = host_camera(f"?size={W}x{H}&queue=2")
    camera.configure(rate_hz=500.0, exposure_us=1000.0)
    check_camera(camera, quiet=external_trigger)


def test_frames_carry_the_configured_id_and_the_info_the_devices():
    camera = host_camera(f"?size={W}x{H}")
    camera.configured_id = "front-left"  # as camera_for_url(url, camera_id=...) names it
    camera.configure(rate_hz=500.0, exposure_us=1000.0)
    with camera:
        frames = [f for f, _ in zip(camera.frames(timeout_s=5.0), range(3))]
    assert {f.camera_id for f in frames} == {"front-left"}
    assert camera.info.device_id == "HOST-CAM_B" and camera.info.serial == "HOST"


@pytest.mark.skipif(
    "MOCAPD_TEST_OAK" not in os.environ,
    reason="no OAK device here: set MOCAPD_TEST_OAK=MXID to test one (it must run free)",
)
def test_real_oak_passes_the_conformance_check():
    camera = camera_for_url(f"oak://{os.environ['MOCAPD_TEST_OAK']}?size=640x400")
    camera.configure(rate_hz=60.0, exposure_us=2000.0)
    check_camera(camera, quiet=external_trigger)  # no pulses on FSIN: no frame


def test_frames_carry_sequence_numbers_mid_exposure_device_time_and_owned_pixels():
    camera = host_camera(f"?size={W}x{H}", skip=frozenset({3, 4}))
    camera.configure(rate_hz=200.0, exposure_us=4000.0)
    with camera:
        frames = [f for _, f in zip(range(6), camera.frames(timeout_s=2.0))]
    assert [f.frame_id for f in frames] == [0, 1, 2, 5, 6, 7]
    assert camera.stats.dropped == 2
    stamps = [100_000_000_000 + k * 5_000_000 - 2_000_000 for k in (0, 1, 2, 5, 6, 7)]  # end − exposure / 2
    assert [f.t_device_ns for f in frames] == stamps
    for f in frames:
        assert f.pixels.shape == (H, W) and f.pixels.flags.owndata and not f.pixels.flags.writeable
        assert (f.pixels == f.frame_id % 256).all() and f.status is FrameStatus.OK
    assert frames[0].camera_id == "HOST-CAM_B"


def test_exposure_and_iso_go_to_the_running_sensor():
    camera = host_camera(f"?size={W}x{H}")
    camera.configure(rate_hz=200.0, exposure_us=1000.0)
    with camera:
        before = next(camera.frames(timeout_s=2.0))
        camera.configure(exposure_us=3000.0, gain_db=12.0)  # sent as a CameraControl, no restart
        after = [f for _, f in zip(range(4), camera.frames(timeout_s=2.0))]
    # Frames end every 5 ms from 100 s on; mid-exposure is half the exposure before the end.
    assert (before.t_device_ns - 100_000_000_000) % 5_000_000 == 5_000_000 - 500_000
    assert (after[-1].t_device_ns - 100_000_000_000) % 5_000_000 == 5_000_000 - 1_500_000
    assert after[-1].frame_id > before.frame_id  # the same pipeline went on
    assert oak.iso_for_gain(12.0) == 398 and oak.iso_for_gain(0.0) == 100


def test_settings_the_sensor_cannot_take_are_value_errors():
    camera = host_camera(f"?size={W}x{H}")
    with camera:
        with pytest.raises(ValueError, match=r"gain_db 30 out of the sensor's range 0\.\.24"):
            camera.configure(gain_db=30.0)
        with pytest.raises(ValueError, match="exposure_us 20000 is longer than a frame at 100 Hz"):
            camera.configure(exposure_us=20_000.0, gain_db=0.0, rate_hz=100.0)
        with pytest.raises(ValueError, match="trigger mode software is not supported"):
            camera.configure(exposure_us=1000.0, trigger_mode=TriggerMode.SOFTWARE)


def test_a_closed_queue_is_a_lost_device_and_no_frame_a_timeout():
    camera = host_camera(f"?size={W}x{H}")
    camera.configure(rate_hz=200.0, exposure_us=1000.0)
    with camera:
        next(camera.frames(timeout_s=2.0))
        camera.configure(trigger_mode=TriggerMode.EXTERNAL)  # restarts the pipeline: no pulse, no frame
        with pytest.raises(DeviceTimeout, match="no frame within 0.2 s"):
            next(camera.frames(timeout_s=0.2))
        assert camera.stats.timeouts == 1
        camera._sensor.stop()  # what unplugging does to the queues
        with pytest.raises(DeviceLost, match="the device is gone"):
            next(camera.frames(timeout_s=2.0))
        assert camera.stats.lost == 1 and not camera.is_open


def test_frames_of_another_type_are_refused_and_short_ones_incomplete():
    camera = host_camera(f"?size={W}x{H}")
    assert camera.frame(gray_frame(0, datetime.timedelta(0), (W, H))).status is FrameStatus.OK
    assert camera.frame(gray_frame(1, datetime.timedelta(0), (W, H // 2))).status is FrameStatus.INCOMPLETE
    nv12 = gray_frame(2, datetime.timedelta(0), (W, H))
    nv12.setType(dai.ImgFrame.Type.NV12)
    with pytest.raises(DeviceError, match="expected GRAY8 frames, got NV12"):
        camera.frame(nv12)


@pytest.mark.parametrize(
    "url, message",
    [
        ("oak://", "expected oak://MXID"),
        ("oak://X?socket=CAM_Z", "socket='CAM_Z': expected a board socket"),
        ("oak://X?sync=later", "sync='later': expected one of snapshot, fsin"),
    ],
)
def test_bad_urls_are_config_errors(url, message):
    with pytest.raises(ConfigError, match=message):
        camera_for_url(url)


def test_a_missing_device_is_a_device_error_and_discovery_finds_none_here():
    if os.environ.get("MOCAPD_TEST_OAK"):
        pytest.skip("an OAK is attached")
    with pytest.raises(DeviceError, match="no OAK device 1844301011B546F500"):
        camera_for_url("oak://1844301011B546F500").open()
    assert oak.discover() == []
