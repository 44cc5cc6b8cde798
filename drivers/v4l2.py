"""V4L2 cameras (UVC webcams, industrial USB cameras) through linuxpy: ``v4l2:///dev/videoN``.

Use the stable ``/dev/v4l/by-id/...`` path where there is one. Parameters:

- ``size=640x480``: the resolution, px (default: the device's current one);
- ``pixel_format=GREY``: GREY (uint8), Y10, Y12, Y16 (uint16, little endian) or YUYV, reduced to its luma (uint8);
  by default the first of GREY, YUYV, Y16, Y12, Y10 the device offers;
- ``buffers=4``: memory-mapped buffers.

``rate_hz`` sets the frame interval; ``exposure_us`` sets ``exposure_time_absolute`` (in 100 µs steps) with
``auto_exposure`` in manual mode. V4L2 gains have no unit, so ``gain_db`` is not applied. Most webcams have no
trigger input: only :attr:`TriggerMode.FREE_RUN` is offered, and such cameras are matched by timestamp.

The frame id is the buffer's 32-bit sequence number, unwrapped, so that the frames the driver drops show as gaps.
``t_device_ns`` is the buffer's kernel timestamp on the monotonic clock (the same clock as ``t_host_ns``), moved
to mid-exposure: forward half the exposure when the driver stamps the start of exposure, back half the exposure
when it stamps the end of the frame (the readout time is not known). A buffer the driver flags as erroneous, or
shorter than an image, is yielded INCOMPLETE. linuxpy copies each frame out of its memory-mapped buffer and queues
the buffer again at once: a frame's pixels are its own, and releasing it only makes them unreadable.
"""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from linuxpy.video import device as v4l2

from mocapd.daemon.core.errors import ConfigError, DeviceError, DeviceLost, DeviceTimeout

from .backend import Found, FrameCounter, positive_int, size_px, url_params
from .camera import Camera, CameraInfo, CameraSettings, Frame, FrameStatus, TriggerMode

log = logging.getLogger(__name__)

CAPTURE = v4l2.BufferType.VIDEO_CAPTURE
MONO_FORMATS = {
    "GREY": np.dtype(np.uint8),
    "YUYV": np.dtype(np.uint8),
    "Y16": np.dtype("<u2"),
    "Y12": np.dtype("<u2"),
    "Y10": np.dtype("<u2"),
}
"""Pixel formats this backend reduces to mono, in order of preference → the pixels' dtype."""
EXPOSURE_UNIT_US = 100
"""``exposure_time_absolute`` counts 100 µs steps."""
MANUAL_EXPOSURE = 1
"""``V4L2_EXPOSURE_MANUAL`` of the ``auto_exposure`` menu."""
GONE = frozenset({errno.ENODEV, errno.ENXIO, errno.EIO})
"""What a read from an unplugged device fails with."""


def _pixel_format(text: str) -> str:
    if text not in MONO_FORMATS:
        raise ValueError(f"expected one of {', '.join(MONO_FORMATS)}")
    return text


PARAMS = {"size": size_px, "pixel_format": _pixel_format, "buffers": positive_int}


def mono(data: bytes, pixel_format: str, width: int, height: int, bytes_per_line: int) -> np.ndarray:
    """The ``(height, width)`` mono image in a V4L2 buffer of ``pixel_format``: a read-only view of ``data``
    (zero-padded when the buffer is short). YUYV keeps its luma, the even bytes."""
    rows = np.frombuffer(data.ljust(height * bytes_per_line, b"\0"), np.uint8, count=height * bytes_per_line).reshape(
        height, bytes_per_line
    )
    if pixel_format == "YUYV":
        return rows[:, : 2 * width : 2]
    dtype = MONO_FORMATS[pixel_format]
    return rows[:, : width * dtype.itemsize].view(dtype)


class V4L2Camera(Camera):
    """One V4L2 capture device. See the module's docstring for the URL and what each frame holds."""

    def __init__(self, url: str):
        super().__init__(url)
        parts = urlsplit(url)
        if parts.netloc or not parts.path:
            raise ConfigError(f"{url}: expected v4l2:///dev/videoN (three slashes)")
        self.path = parts.path
        self.params = url_params(url, PARAMS)
        self._device: v4l2.Device | None = None
        self._capture: v4l2.VideoCapture | None = None
        self._format: v4l2.Format | None = None
        self._info: CameraInfo | None = None
        self._rate_hz: float | None = None
        self._warned: set[str] = set()
        self._counter = FrameCounter(2**32)

    @property
    def info(self) -> CameraInfo:
        if self._info is None:
            raise RuntimeError(f"{self.url}: info is known once the camera is open")
        return self._info

    # --- lifecycle -----------------------------------------------------------------------------------------------

    def _open(self) -> None:
        device = v4l2.Device(self.path, blocking=False)
        try:
            device.open()
        except OSError as e:
            raise DeviceError(f"{self.url}: cannot open {self.path}: {e.strerror}") from e
        try:
            self._configure_format(device)
        except OSError as e:
            device.close()
            raise DeviceError(f"{self.url}: cannot set the format: {e.strerror}") from e
        except ConfigError:
            device.close()
            raise
        self._device, self._rate_hz = device, None
        self._counter.restart()

    def _configure_format(self, device: v4l2.Device) -> None:
        if v4l2.Capability.VIDEO_CAPTURE not in device.info.device_capabilities:
            raise ConfigError(f"{self.url}: {self.path} is not a video capture device")
        offered = [f.pixel_format.name for f in device.info.formats if f.type == CAPTURE]
        wanted = self.params.get("pixel_format") or next((f for f in MONO_FORMATS if f in offered), None)
        if wanted not in offered:
            raise ConfigError(
                f"{self.url}: no {wanted or 'mono or YUYV'} format (the device offers {', '.join(offered) or 'none'})"
            )
        current = device.get_format(CAPTURE)
        width, height = self.params.get("size", (current.width, current.height))
        device.set_format(CAPTURE, width, height, v4l2.PixelFormat[wanted])
        fmt = device.get_format(CAPTURE)
        if (fmt.width, fmt.height, fmt.pixel_format.name) != (width, height, wanted):
            raise ConfigError(
                f"{self.url}: asked for {width}x{height} {wanted}, the device gives "
                f"{fmt.width}x{fmt.height} {fmt.pixel_format.name}"
            )
        self._format = fmt
        info = device.info
        self._info = CameraInfo(
            Path(self.path).name,
            self.url,
            (fmt.width, fmt.height),
            wanted,
            (TriggerMode.FREE_RUN,),
            vendor=info.driver,
            model=info.card,
            serial=info.bus_info,
        )

    def _close(self) -> None:
        device, capture, self._device, self._capture = self._device, self._capture, None, None
        try:
            if capture is not None:
                capture.close()
        except OSError as e:
            log.info("%s: stopping the stream failed (the device may be gone): %s", self.url, e.strerror)
        finally:
            device.close()

    def _apply(self, settings: CameraSettings) -> None:
        if settings.trigger_mode is not TriggerMode.FREE_RUN:
            raise ValueError(f"{self.url}: trigger mode {settings.trigger_mode.value} is not supported")
        if settings.gain_db and "gain" not in self._warned:
            self._warned.add("gain")
            log.warning("%s: V4L2 gains have no unit: gain_db %g is not applied", self.url, settings.gain_db)
        try:
            self._set_exposure(settings.exposure_us)
            if settings.rate_hz != self._rate_hz:
                self._stop_stream()
                self._device.set_fps(CAPTURE, settings.rate_hz)
                self._rate_hz = settings.rate_hz
            if self._capture is None:
                self._capture = v4l2.VideoCapture(self._device, size=self.params.get("buffers", 4))
                self._capture.open()
        except OSError as e:
            raise DeviceError(f"{self.url}: cannot apply {settings}: {e.strerror}") from e

    def _set_exposure(self, exposure_us: float) -> None:
        controls = self._device.controls
        try:
            auto, absolute = controls[v4l2.ControlID.EXPOSURE_AUTO], controls[v4l2.ControlID.EXPOSURE_ABSOLUTE]
        except KeyError:
            raise DeviceError(
                f"{self.url}: the device has no manual exposure (auto_exposure and exposure_time_absolute)"
            ) from None
        steps = round(exposure_us / EXPOSURE_UNIT_US)
        if not absolute.minimum <= steps <= absolute.maximum:
            raise ValueError(
                f"{self.url}: exposure_us {exposure_us:g} out of the device's range "
                f"{absolute.minimum * EXPOSURE_UNIT_US}..{absolute.maximum * EXPOSURE_UNIT_US}"
            )
        auto.value = MANUAL_EXPOSURE
        absolute.value = steps

    def _stop_stream(self) -> None:
        if self._capture is not None:
            self._capture.close()
            self._capture = None
            self._counter.restart()

    # --- frames --------------------------------------------------------------------------------------------------

    def _frames(self, timeout_s: float) -> Iterator[Frame]:
        while self._capture is not None:
            frame = self._next(timeout_s)
            if frame is not None:
                yield frame

    def _next(self, timeout_s: float) -> Frame | None:
        """The next frame (its pixels copied out and the buffer queued again by linuxpy), None for a repeat."""
        device, source = self._device, self._capture.buffer
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_s = deadline - time.monotonic()
            try:
                ready, _, _ = device.io.select.select((device,), (), (), max(remaining_s, 0.0))
                if ready:
                    raw = source.raw_read()
                    break
            except BlockingIOError:
                pass  # woken, but the buffer was not done yet
            except OSError as e:
                if e.errno not in GONE:
                    raise DeviceError(f"{self.url}: reading a frame failed: {e.strerror}") from e
                self.stats.lost += 1
                self.close()
                raise DeviceLost(f"{self.url}: the device is gone ({e.strerror})") from e
            if remaining_s <= 0:
                self.stats.timeouts += 1
                raise DeviceTimeout(f"{self.url}: no frame within {timeout_s} s")
        return self._frame(raw.data, raw.buff)

    def _frame(self, data: bytes, buff: v4l2.raw.v4l2_buffer) -> Frame | None:
        frame_id = self._counter.unwrap(buff.sequence)
        if frame_id is None:
            return None
        fmt, (width, height) = self._format, self.info.resolution
        complete = buff.bytesused >= height * fmt.bytes_per_line and not buff.flags & v4l2.BufferFlag.ERROR
        pixels = mono(bytes(data), self.info.pixel_format, width, height, fmt.bytes_per_line)  # bytes: a copy
        return Frame(
            self.camera_id,
            frame_id,
            None,
            self._mid_exposure_ns(buff),
            time.monotonic_ns(),
            FrameStatus.OK if complete else FrameStatus.INCOMPLETE,
            pixels,
        )

    def _mid_exposure_ns(self, buff: v4l2.raw.v4l2_buffer) -> int:
        stamp_ns = buff.timestamp.secs * 1_000_000_000 + buff.timestamp.usecs * 1000
        clock = buff.flags & v4l2.BufferFlag.TIMESTAMP_MASK
        if clock != v4l2.BufferFlag.TIMESTAMP_MONOTONIC and "clock" not in self._warned:
            self._warned.add("clock")
            log.warning("%s: the driver's timestamps are not on the monotonic clock (flags %#x)", self.url, clock)
        half_ns = int(self.settings.exposure_us * 500)
        start_of_exposure = buff.flags & v4l2.BufferFlag.TSTAMP_SRC_MASK == v4l2.BufferFlag.TSTAMP_SRC_SOE
        return stamp_ns + half_ns if start_of_exposure else stamp_ns - half_ns


def from_url(url: str) -> V4L2Camera:
    return V4L2Camera(url)


def discover(root: str = "/dev") -> list[Found]:
    """The V4L2 capture devices ``root/video*`` and the mono formats each offers."""
    found = []
    for path in sorted(Path(root).glob("video*")):
        try:
            with v4l2.Device(path) as device:
                info = device.info
                if v4l2.Capability.VIDEO_CAPTURE not in info.device_capabilities:
                    continue  # an output or metadata node
                offered = [f.pixel_format.name for f in info.formats if f.type == CAPTURE]
        except OSError as e:
            if e.errno != errno.ENOTTY:  # ENOTTY: not a V4L2 device at all
                found.append(Found(f"v4l2://{path}", f"cannot be opened: {e.strerror}"))
            continue
        usable = [f for f in MONO_FORMATS if f in offered]
        formats = ", ".join(usable) if usable else f"no mono format (offers {', '.join(offered) or 'none'})"
        found.append(Found(f"v4l2://{path}", f"{info.card} ({info.driver}, {info.bus_info}): {formats}"))
    return found
