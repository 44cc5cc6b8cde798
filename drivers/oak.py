"""Luxonis OAK cameras through depthai 3: one mono sensor of a device, ``oak://MXID``.

``MXID`` is the device id ``mocapd devices`` lists (``14442C10D13EABCE00``). Parameters:

- ``socket=CAM_B``: the sensor's board socket (CAM_B and CAM_C are the mono pair of an OAK-D);
- ``size=1280x800``: the resolution of the GRAY8 output, px;
- ``sync=snapshot``: how :attr:`TriggerMode.EXTERNAL` uses the sensor's FSIN input: ``snapshot`` takes one frame
  per rising edge (``setExternalTrigger``), ``fsin`` streams at ``rate_hz`` with each frame started by a pulse
  (``setFrameSyncMode(INPUT)``; the pulses must come at that rate);
- ``queue=4``: frames the host queue holds before it drops the oldest.

Exposure is manual: ``exposure_us`` and an ISO of ``100 · 10^(gain_db / 20)`` (100..1600, 0..24 dB). A change of
exposure or gain is sent to the running sensor; a change of rate or trigger mode restarts the pipeline.

The frame id is depthai's sequence number; ``t_device_ns`` the device's monotonic clock at mid-exposure
(``getTimestampDevice(MIDDLE)``: depthai stamps the end of exposure and moves it back half the exposure);
``t_host_ns`` is ``time.monotonic_ns()`` when the frame was taken off the queue. The pixels are copied out of the
``ImgFrame``: a frame's pixels are its own, and releasing it only makes them unreadable.

The camera works on a :class:`Sensor`: depthai's own output ``MessageQueue`` of ``ImgFrame`` messages and the
input queue of the sensor's ``CameraControl`` messages. :func:`device_sensor` builds it on a device; depthai 3
cannot build a camera pipeline without one, so the tests build a host-only pipeline with the same queues.
"""

from __future__ import annotations

import dataclasses
import datetime
import logging
import time
from collections.abc import Callable, Iterator
from urllib.parse import urlsplit

import depthai as dai
import numpy as np

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout

from .backend import Found, FrameCounter, positive_int, size_px, url_params
from .camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode

log = logging.getLogger(__name__)

ISO_RANGE = (100, 1600)
"""The sensitivity range of the OAK mono sensors (OV9282, OV7251): 1× to 16× analogue gain."""
SYNC_MODES = ("snapshot", "fsin")


def _socket(text: str) -> dai.CameraBoardSocket:
    try:
        return dai.CameraBoardSocket.__members__[text]
    except KeyError:
        raise ValueError("expected a board socket such as CAM_B or CAM_C") from None


def _sync(text: str) -> str:
    if text not in SYNC_MODES:
        raise ValueError(f"expected one of {', '.join(SYNC_MODES)}")
    return text


PARAMS = {"socket": _socket, "size": size_px, "sync": _sync, "queue": positive_int}


def iso_for_gain(gain_db: float) -> int:
    """The ISO sensitivity of a gain in dB: ISO 100 is unity gain."""
    return round(ISO_RANGE[0] * 10 ** (gain_db / 20))


def timedelta_ns(delta: datetime.timedelta) -> int:
    """A timedelta in whole nanoseconds (depthai's timestamps reach Python with µs resolution)."""
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def exposure_control(settings: CameraSettings) -> dai.CameraControl:
    """The control message for ``settings``' manual exposure (µs) and ISO."""
    return dai.CameraControl().setManualExposure(round(settings.exposure_us), iso_for_gain(settings.gain_db))


@dataclasses.dataclass
class Sensor:
    """What a running pipeline gives the camera: the GRAY8 frames and the sensor's control input."""

    frames: dai.MessageQueue
    controls: dai.InputQueue
    stop: Callable[[], None]
    """Stop the pipeline and release the device."""


SensorBuilder = Callable[["OakCamera", CameraSettings], Sensor]


class OakCamera(Camera):
    """One mono sensor of an OAK device. ``build`` starts its pipeline (:func:`device_sensor` by default)."""

    def __init__(self, url: str, *, build: SensorBuilder | None = None):
        super().__init__(url)
        parts = urlsplit(url)
        self.mxid = parts.netloc or parts.path.lstrip("/")
        if not self.mxid:
            raise ConfigError(f"{url}: expected oak://MXID (the device id mocapd devices lists)")
        params = url_params(url, PARAMS)
        self.socket: dai.CameraBoardSocket = params.get("socket", dai.CameraBoardSocket.CAM_B)
        self.size: tuple[int, int] = params.get("size", (1280, 800))
        self.sync: str = params.get("sync", "snapshot")
        self.queue_size: int = params.get("queue", 4)
        self._build = build or device_sensor
        self._sensor: Sensor | None = None
        self._running_as: tuple[TriggerMode, float] | None = None
        self._counter = FrameCounter(None)

    @property
    def info(self) -> CameraInfo:
        return CameraInfo(
            f"{self.mxid}-{self.socket.name}",
            self.url,
            self.size,
            "Mono8",
            (TriggerMode.FREE_RUN, TriggerMode.EXTERNAL),
            vendor="Luxonis",
            model="OAK",
            serial=self.mxid,
        )

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def _open(self) -> None:
        self._running_as = None
        self._counter.restart()

    def _close(self) -> None:
        sensor, self._sensor = self._sensor, None
        if sensor is not None:
            sensor.stop()

    def _apply(self, settings: CameraSettings) -> None:
        lo, hi = ISO_RANGE
        if not lo <= iso_for_gain(settings.gain_db) <= hi:
            raise ValueError(
                f"{self.url}: gain_db {settings.gain_db:g} out of the sensor's range 0..24 (ISO {lo}..{hi})"
            )
        if settings.exposure_us > 1e6 / settings.rate_hz:
            raise ValueError(
                f"{self.url}: exposure_us {settings.exposure_us:g} is longer than a frame at {settings.rate_hz:g} Hz"
            )
        if settings.trigger_mode not in self.info.trigger_modes:
            raise ValueError(f"{self.url}: trigger mode {settings.trigger_mode.value} is not supported")
        try:
            if self._running_as != (settings.trigger_mode, settings.rate_hz):
                self._close()
                self._sensor = self._build(self, settings)
                self._running_as = (settings.trigger_mode, settings.rate_hz)
                self._counter.restart()
            else:
                self._sensor.controls.send(exposure_control(settings))
        except RuntimeError as e:
            raise DeviceError(f"{self.url}: cannot start the sensor: {e}") from e

    # --- frames --------------------------------------------------------------------------------------------------

    def _frames(self, timeout_s: float) -> Iterator[Frame]:
        while (sensor := self._sensor) is not None:
            try:
                message = sensor.frames.get(datetime.timedelta(seconds=timeout_s))
            except dai.MessageQueue.QueueException as e:  # the queue closed: the device went away
                if self._sensor is None:
                    return
                self.stats.lost += 1
                self.close()
                raise DeviceLost(f"{self.url}: the device is gone ({e})") from e
            if message is None:
                self.stats.timeouts += 1
                raise DeviceTimeout(f"{self.url}: no frame within {timeout_s} s")
            del sensor
            frame = self.frame(message)
            if frame is not None:
                yield frame

    def frame(self, img: dai.ImgFrame) -> Frame | None:
        """The Frame of one GRAY8 ``ImgFrame``, its pixels copied out; None for a repeated sequence number."""
        if img.getType() != dai.ImgFrame.Type.GRAY8:
            raise DeviceError(f"{self.url}: expected GRAY8 frames, got {img.getType().name}")
        frame_id = self._counter.unwrap(img.getSequenceNum())
        if frame_id is None:
            return None
        width, height = self.size
        stride = img.getStride()
        complete = (img.getWidth(), img.getHeight()) == (width, height) and stride >= width
        data = img.getData()
        if complete and data.size >= height * stride:
            pixels = data[: height * stride].reshape(height, stride)[:, :width].copy()
        else:
            complete, pixels = False, np.zeros((height, width), np.uint8)
        return Frame(
            self.camera_id,
            frame_id,
            None,
            timedelta_ns(img.getTimestampDevice(dai.CameraExposureOffset.MIDDLE)),
            time.monotonic_ns(),
            FrameStatus.OK if complete else FrameStatus.INCOMPLETE,
            pixels,
        )


def device_sensor(camera: OakCamera, settings: CameraSettings) -> Sensor:
    """Open the device ``camera.mxid`` and start a pipeline: its mono sensor at ``settings.rate_hz``, manual
    exposure, FSIN sync for :attr:`TriggerMode.EXTERNAL`, a GRAY8 output of ``camera.size``."""
    found, info = dai.Device.getDeviceById(camera.mxid)
    if not found:
        raise DeviceError(
            f"{camera.url}: no OAK device {camera.mxid} (DEPTHAI_SEARCH_TIMEOUT sets how long depthai looks, in ms)"
        )
    device = dai.Device(info)
    try:
        pipeline = dai.Pipeline(device)
        node = pipeline.create(dai.node.Camera).build(camera.socket, sensorFps=settings.rate_hz)
        control = node.initialControl
        control.setManualExposure(round(settings.exposure_us), iso_for_gain(settings.gain_db))
        if settings.trigger_mode is TriggerMode.EXTERNAL:
            if camera.sync == "fsin":
                control.setFrameSyncMode(dai.CameraControl.FrameSyncMode.INPUT)
            else:
                control.setExternalTrigger(1, 0)
        output = node.requestOutput(camera.size, type=dai.ImgFrame.Type.GRAY8, fps=settings.rate_hz)
        frames = output.createOutputQueue(camera.queue_size, False)
        controls = node.inputControl.createInputQueue()
        pipeline.start()
    except RuntimeError:
        device.close()
        raise

    def stop() -> None:
        pipeline.stop()
        pipeline.wait()
        device.close()

    return Sensor(frames, controls, stop)


def from_url(url: str) -> OakCamera:
    return OakCamera(url)


def discover() -> list[Found]:
    """The OAK devices depthai finds (within ``DEPTHAI_SEARCH_TIMEOUT`` ms), booted or not."""
    return [
        Found(
            f"oak://{info.deviceId}",
            f"{info.platform.name} over {info.protocol.name}, {info.state.name}"
            + (f" ({info.name})" if info.name else ""),
        )
        for info in dai.Device.getAllAvailableDevices()
    ]
